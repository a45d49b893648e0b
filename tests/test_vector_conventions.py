"""The native vector env against Gymnasium's own ``SyncVectorEnv`` of the single env.

``gym.make_vec(id, vectorization_mode="vector_entry_point")`` (the native
:class:`~particle_gym.envs.vector.ParticleVectorEnv`) and ``gym.make_vec(id,
vectorization_mode="sync")`` (N ``gym.make(id)`` envs in a ``SyncVectorEnv``) are run side by
side from the same seeds with the same random actions, in each of Gymnasium's three autoreset
modes, for every registered id, through episodes that end: the observations, rewards,
terminations, truncations and infos must be equivalent in the sense of Gymnasium's
``data_equivalence`` (same types, same dict keys, same dtypes and shapes), with every number
bitwise equal (both run the same compiled physics). Infos are compared whole, so a key must be
present exactly when Sync has it, masks included.

Gymnasium refuses ``vector_kwargs`` in "vector_entry_point" mode (``make_vec`` raises), so the
native env takes ``autoreset_mode`` as a keyword argument and Sync takes it in ``vector_kwargs``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import particle_gym
from particle_gym.envs.vector import ParticleVectorEnv

ENV_IDS = list(particle_gym.ENVS)
REACH = "particle_gym/ChainReach-v0"
MODES = list(AutoresetMode)
MODE_IDS = [m.value for m in MODES]


# --- helpers -----------------------------------------------------------------------------------

def make_pair(env_id: str, num_envs: int, mode: AutoresetMode, **kwargs):
    """(native, sync) vector envs of ``env_id`` with the same arguments."""
    native = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                          autoreset_mode=mode, **kwargs)
    sync = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": mode}, **kwargs)
    assert isinstance(native, ParticleVectorEnv) and isinstance(sync, SyncVectorEnv)
    return native, sync


def assert_identical(native, sync, where: str = "") -> None:
    """``data_equivalence(native, sync, exact=True)`` and, beyond it, every float bitwise equal
    (``==`` would let 0.0 equal -0.0 and never let NaN equal NaN); ``where`` locates a
    difference in the message."""
    assert data_equivalence(native, sync, exact=True), _difference(native, sync, where)
    _assert_same_bits(native, sync, where)


def _assert_same_bits(a, b, where: str) -> None:
    if isinstance(a, dict):
        for key in a:
            _assert_same_bits(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (tuple, list)):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_bits(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray) and a.dtype == object:
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_bits(x, y, f"{where}[{i}]")
    elif isinstance(a, (np.ndarray, np.generic, float)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes(), f"{where}: {a!r} != {b!r}"


def _difference(a, b, where: str) -> str:
    """The first place where ``a`` and ``b`` are not data-equivalent, for the failure message."""
    if type(a) is not type(b):
        return f"{where}: type {type(a).__name__} != {type(b).__name__}"
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return (f"{where}: keys only native {sorted(a.keys() - b.keys())}, only sync "
                    f"{sorted(b.keys() - a.keys())}")
        for key in a:
            if not data_equivalence(a[key], b[key], exact=True):
                return _difference(a[key], b[key], f"{where}[{key!r}]")
    if isinstance(a, (tuple, list)):
        if len(a) != len(b):
            return f"{where}: length {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if not data_equivalence(x, y, exact=True):
                return _difference(x, y, f"{where}[{i}]")
    if isinstance(a, np.ndarray) and (a.dtype != b.dtype or a.shape != b.shape):
        return f"{where}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"
    return f"{where}: {a!r} != {b!r}"


def run_side_by_side(env_id, mode, num_envs=4, max_episode_steps=6, n_steps=30, seed=11,
                     **kwargs):
    """Step the native env and Sync together; every result must be identical. Returns the
    (num_envs,) count of episode ends per env and the list of steps on which some env ended."""
    native, sync = make_pair(env_id, num_envs, mode, max_episode_steps=max_episode_steps,
                             **kwargs)
    assert_identical(native.reset(seed=seed), sync.reset(seed=seed), "reset")
    rng = np.random.default_rng(seed)
    ends = np.zeros(num_envs, dtype=np.int64)
    end_steps = []
    for t in range(n_steps):
        actions = rng.uniform(-1.0, 1.0, native.action_space.shape)
        result = native.step(actions)
        assert_identical(result, sync.step(actions), f"step {t}")
        done = result[2] | result[3]
        ends += done
        if done.any():
            end_steps.append(done)
            if mode == AutoresetMode.DISABLED:  # the user resets the ended envs
                assert_identical(native.reset(options={"reset_mask": done.copy()}),
                                 sync.reset(options={"reset_mask": done.copy()}),
                                 f"reset_mask after step {t}")
    native.close()
    sync.close()
    return ends, end_steps


# --- native == Sync, step by step ----------------------------------------------------------------

@pytest.mark.parametrize("mode", MODES, ids=MODE_IDS)
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_episodes_ending_together_match_sync(env_id, mode):
    """Time limits only: every env ends (and resets) on the same steps."""
    ends, end_steps = run_side_by_side(env_id, mode)
    assert ends.min() >= 3
    assert all(done.all() for done in end_steps)


# Terminations at different times in different envs: ChainReach with a success radius that
# random actions reach, and every task in a setting that diverges (semi-implicit Euler with
# stiff springs at the edge of its stability limit), as tests/test_vector.py uses.
STAGGERED = [(REACH, dict(success_radius=0.6))] + [
    (env_id, dict(spring_stiffness=1e4, restitution=1.0, max_force=50.0,
                  integrator="semi_implicit_euler", substeps=16)) for env_id in ENV_IDS]


@pytest.mark.parametrize("mode", MODES, ids=MODE_IDS)
@pytest.mark.parametrize(("env_id", "kwargs"), STAGGERED,
                         ids=["ChainReach-success"] + [f"{i.split('/')[1]}-diverging"
                                                        for i in ENV_IDS])
def test_episodes_ending_apart_match_sync(env_id, kwargs, mode):
    ends, end_steps = run_side_by_side(env_id, mode, num_envs=5, max_episode_steps=12,
                                       n_steps=40, **kwargs)
    assert ends.min() >= 1
    # some step ends the episodes of some envs and not of the others
    assert any(0 < done.sum() < len(done) for done in end_steps)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_mask_resets_only_the_masked_envs_as_sync_does(env_id):
    """DISABLED: ``reset(options={"reset_mask": m})`` mid-episode, with and without seeds."""
    native, sync = make_pair(env_id, 4, AutoresetMode.DISABLED)
    assert_identical(native.reset(seed=3), sync.reset(seed=3), "reset")
    rng = np.random.default_rng(3)
    masks = [np.array([True, False, True, False]), np.array([False, False, False, True]),
             np.ones(4, dtype=np.bool_)]
    for k, mask in enumerate(masks):
        for t in range(3):
            actions = rng.uniform(-1.0, 1.0, native.action_space.shape)
            assert_identical(native.step(actions), sync.step(actions), f"round {k} step {t}")
        seed = {0: 40, 1: [20, None, 22, None]}.get(k)
        assert_identical(native.reset(seed=seed, options={"reset_mask": mask.copy()}),
                         sync.reset(seed=seed, options={"reset_mask": mask.copy()}),
                         f"reset_mask {mask}")
        assert_identical(native.np_random_seed, sync.np_random_seed, "np_random_seed")


BAD_MASKS = {"list": [True, False, True, False], "int dtype": np.array([1, 0, 1, 0]),
             "shape": np.ones(3, dtype=np.bool_), "no True": np.zeros(4, dtype=np.bool_)}


@pytest.mark.parametrize("mask", list(BAD_MASKS.values()), ids=list(BAD_MASKS))
def test_bad_reset_mask_raises_what_sync_raises_and_changes_nothing(mask):
    native, sync = make_pair(REACH, 4, AutoresetMode.DISABLED)
    assert_identical(native.reset(seed=8), sync.reset(seed=8), "reset")
    with pytest.raises((TypeError, ValueError)) as from_sync:
        sync.reset(options={"reset_mask": mask})
    with pytest.raises(type(from_sync.value), match="reset_mask"):
        native.reset(options={"reset_mask": mask})
    actions = np.full(native.action_space.shape, -0.5)
    assert_identical(native.step(actions), sync.step(actions), "after the refused reset")


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_disabled_mode_refuses_a_step_before_the_ended_envs_are_reset(env_id):
    native = gym.make_vec(env_id, num_envs=2, autoreset_mode=AutoresetMode.DISABLED,
                          max_episode_steps=2)
    native.reset(seed=0)
    zero = np.zeros(native.action_space.shape)
    native.step(zero)
    assert native.step(zero)[3].all()
    with pytest.raises(gym.error.ResetNeeded, match="reset_mask"):
        native.step(zero)
    native.reset(options={"reset_mask": np.array([True, True])})
    native.step(zero)


# --- seeds ---------------------------------------------------------------------------------------

def test_np_random_seed_is_what_sync_returns():
    native, sync = make_pair(REACH, 3, AutoresetMode.NEXT_STEP)
    # before any reset both draw fresh seeds: a tuple of num_envs Python ints
    for envs in (native, sync):
        seeds = envs.np_random_seed
        assert type(seeds) is tuple and len(seeds) == 3
        assert all(type(s) is int and s >= 0 for s in seeds)
        assert envs.np_random_seed == seeds  # drawn once, then kept
    for seed in (7, [4, 9, 1]):
        native.reset(seed=seed)
        sync.reset(seed=seed)
        assert_identical(native.np_random_seed, sync.np_random_seed, f"seed={seed}")
    # a reset without a seed keeps each env's stream and its seed
    native.reset()
    sync.reset()
    assert_identical(native.np_random_seed, sync.np_random_seed, "seed=None")
    assert native.np_random_seed == (4, 9, 1)
    # a None entry keeps that env's seed, the others are reseeded
    native.reset(seed=[None, 30, 31])
    sync.reset(seed=[None, 30, 31])
    assert_identical(native.np_random_seed, sync.np_random_seed, "seed=[None, 30, 31]")
    # the generators are the per-env streams, in the same states
    for a, b in zip(native.np_random, sync.np_random, strict=True):
        assert isinstance(a, np.random.Generator)
        assert a.bit_generator.state == b.bit_generator.state


# --- bad actions ---------------------------------------------------------------------------------

@pytest.mark.parametrize("action", [0, 0.5, None], ids=["int", "float", "None"])
def test_an_action_that_is_not_an_array_raises_type_error_as_sync_does(action):
    native, sync = make_pair(REACH, 2, AutoresetMode.NEXT_STEP)
    for envs in (native, sync):
        envs.reset(seed=0)
        with pytest.raises(TypeError):
            envs.step(action)
    with pytest.raises(TypeError, match="action"):
        native.step(action)
    # nothing changed: the envs still agree
    actions = np.full(native.action_space.shape, 0.25)
    assert_identical(native.step(actions), sync.step(actions), "after the refused step")


# --- rendering -----------------------------------------------------------------------------------

def test_rgb_array_frames_match_sync():
    pytest.importorskip("pygame")
    native, sync = make_pair(REACH, 2, AutoresetMode.NEXT_STEP, render_mode="rgb_array")
    native.reset(seed=1)
    sync.reset(seed=1)
    actions = np.full(native.action_space.shape, 0.5)
    native.step(actions)
    sync.step(actions)
    frames = native.render()
    assert type(frames) is tuple and len(frames) == 2
    assert_identical(frames, sync.render(), "render")


@pytest.mark.parametrize("mode", MODES, ids=MODE_IDS)
def test_human_mode_draws_a_window_on_reset_and_step(monkeypatch, mode):
    """Headless (SDL's dummy video driver): reset and step draw the tiled window without a
    render() call, as a "human" env does; render() returns None."""
    pygame = pytest.importorskip("pygame")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    native = gym.make_vec(REACH, num_envs=3, render_mode="human", autoreset_mode=mode,
                          max_episode_steps=2)
    assert native.render_mode == "human"
    flips = []
    monkeypatch.setattr(pygame.display, "flip", lambda: flips.append(1))
    native.reset(seed=0)
    assert len(flips) == 1
    zero = np.zeros(native.action_space.shape)
    for _ in range(4):
        _, _, terminated, truncated, _ = native.step(zero)
        if mode == AutoresetMode.DISABLED and (terminated | truncated).any():
            native.reset(options={"reset_mask": terminated | truncated})
    assert len(flips) >= 5
    # three envs tile two by two
    single = gym.make(REACH, render_mode="rgb_array")
    single.reset(seed=0)
    h, w, _ = single.render().shape
    single.close()
    window = pygame.display.get_surface()
    assert window is not None and window.get_size() == (2 * w, 2 * h)
    assert native.render() is None
    native.close()
    assert not pygame.display.get_init()
