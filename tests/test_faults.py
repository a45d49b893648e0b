"""Regression tests for bad and extreme input: one test per fault of the hardening list.

Each test states the fault it guards against. The promises checked after an accepted input:
finite rewards and infos, observations inside ``observation_space`` and no particle outside the
box's walls (see :func:`check_episode`).
"""

from __future__ import annotations

import dataclasses
import re

import gymnasium as gym
import numpy as np
import pytest

import particle_gym  # noqa: F401  (registers the ids)
from particle_gym.envs.batch import Batch
from particle_gym.envs.env import ParticleEnv
from particle_gym.physics.collisions import TOUCH

REACH = "particle_gym/ChainReach-v0"
BOUNCE = "particle_gym/ChainBounce-v0"
HOLD = "particle_gym/ChainHold-v0"
IDS = (REACH, BOUNCE, HOLD)

# m: how far behind a wall a returned particle may be. The contact model puts a particle that
# arrives within TOUCH of a plane on it (x -= depth * N), which leaves a round-off depth of about
# one ulp of |x|.
WALL_TOLERANCE = TOUCH


def make(env_id: str, **kwargs):
    """The env without Gymnasium's wrappers (and without the kwargs ``gym.make`` appends to a
    refusal's message, so a test of the message sees only the env's own words)."""
    return ParticleEnv(gym.spec(env_id).kwargs["task"], **kwargs)


def fit_bounce(env_id: str, kwargs: dict) -> dict:
    """``kwargs`` plus, for ChainBounce in a box lower than its default heights, a target and a
    start height inside the box."""
    if env_id != BOUNCE or "box_size" not in kwargs:
        return kwargs
    size = kwargs["box_size"]
    height = size if np.isscalar(size) else size[1]
    return {"target_height": min(1.5, height), "start_height": min(0.5, height), **kwargs}


def outside_walls(env) -> float:
    """m, the largest depth of any particle behind any wall of the env's model (<= 0 if all are
    in front of every wall): max over particles i and walls w of -(x_i - P_w) . N_w."""
    batch = env.unwrapped.batch
    walls = batch.system.model.walls
    x = batch.system.x[0]  # (n, d)
    depth = np.einsum("iwk,wk->iw", x[:, None, :] - walls.point[None], walls.normal)
    return float(-depth.min())


def check_episode(env, steps: int = 200, seed: int = 0) -> None:
    """Reset and step ``steps`` uniform random actions (resetting when an episode ends),
    asserting the promises after the reset and after every step."""
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    assert env.observation_space.contains(obs), "reset observation outside observation_space"
    assert outside_walls(env) <= WALL_TOLERANCE
    for i in range(steps):
        action = rng.uniform(-1.0, 1.0, env.action_space.shape)
        obs, reward, terminated, truncated, info = env.step(action)
        assert np.isfinite(reward), f"step {i}: reward {reward}"
        bad = {k: v for k, v in info.items() if not np.all(np.isfinite(v))}
        assert not bad, f"step {i}: non-finite info {bad}"
        low, high = env.observation_space.low, env.observation_space.high
        assert env.observation_space.contains(obs), (
            f"step {i}: observation outside observation_space at "
            f"{np.flatnonzero((obs < low) | (obs > high))}")
        assert outside_walls(env) <= WALL_TOLERANCE, f"step {i}: a particle outside the walls"
        if terminated or truncated:
            env.reset()


def refusal(excinfo, name: str, value) -> str:
    """The message of a refusal, after checking it names ``name``, a range and ``value``."""
    message = str(excinfo.value)
    assert name in message, message
    assert repr(value) in message or str(value) in message, message
    assert re.search(r"[\[(][^\])]*,[^\])]*[\])]|one of", message), f"no range in: {message}"
    return message


def state(env):
    """Everything a refused call must leave unchanged: positions, velocities, time and the
    env's random stream."""
    batch = env.unwrapped.batch
    return (batch.system.x.copy(), batch.system.v.copy(), batch.system.t.copy(),
            env.unwrapped.np_random.bit_generator.state)


def assert_same_state(before, after) -> None:
    for a, b in zip(before[:3], after[:3], strict=True):
        np.testing.assert_array_equal(a, b)
    assert before[3] == after[3]


# --- 7. values that passed validation and failed later, or were stored unconverted ---------------

@pytest.mark.parametrize("env_id, name, value", [
    (BOUNCE, "target_height", "1.0"),
    (REACH, "spring_damping", "0.5"),
    (REACH, "restitution", "0.5"),
    (REACH, "success_radius", "0.1"),
    (REACH, "ctrl_cost_weight", "0.1"),
    (BOUNCE, "ctrl_cost_weight", "0.1"),
    (HOLD, "wind_force", "0.6"),
])
def test_numeric_strings_are_refused_naming_the_parameter(env_id, name, value):
    """Fault: numeric strings were stored as strings (and failed inside numba at the first
    step)."""
    with pytest.raises(ValueError) as excinfo:
        make(env_id, **{name: value})
    refusal(excinfo, name, value)


@pytest.mark.parametrize("name, value, kind", [
    ("n_particles", np.uint64(4), int),
    ("n_particles", np.int32(3), int),
    ("dim", np.int8(3), int),
    ("spring_damping", np.float32(0.5), float),
    ("restitution", np.float16(0.5), float),
    ("ctrl_cost_weight", 1, float),
    ("success_radius", np.int64(1), float),
    ("box_size", np.float32(3.0), tuple),
])
def test_numpy_and_int_values_are_stored_converted(name, value, kind):
    """Fault: n_particles=np.uint64(4) failed inside numba at the first step; values were
    stored as given."""
    env = gym.make(REACH, **{name: value})
    stored = getattr(env.unwrapped.params, name)
    assert type(stored) is kind
    if kind is tuple:
        assert all(type(s) is float for s in stored)
    check_episode(env, steps=20)


@pytest.mark.parametrize("env_id, name, value", [
    (REACH, "dim", 2.0),
    (REACH, "n_particles", 4.0),
    (REACH, "integrator", ["rk4"]),
    (REACH, "integrator", "RK4"),
    (REACH, "substeps", 2.5),
    (REACH, "substeps", "3"),
    (REACH, "actuated", 1),
    (REACH, "parallel", "yes"),
    (REACH, "box_size", "2.0"),
    (REACH, "box_size", (2.0, 2.0, 2.0)),
    (REACH, "box_size", (2.0, None)),
    (REACH, "gravity", None),
    (REACH, "gravity", True),
    (REACH, "gravity", 1 + 0j),
    (REACH, "max_force", float("nan")),
    (REACH, "ctrl_dt", float("inf")),
    (BOUNCE, "start_height", [0.5]),
    (HOLD, "wind_frequency", np.array([0.4, 0.5])),
])
def test_wrong_types_name_the_parameter(env_id, name, value):
    """Fault: dim=2.0, integrator=['rk4'] and others gave errors that did not name the
    parameter."""
    with pytest.raises(ValueError) as excinfo:
        make(env_id, **{name: value})
    message = str(excinfo.value)
    assert name in message, message
    assert re.search(r"[\[(][^\])]*,[^\])]*[\])]|one of", message), message


def test_render_mode_refusal_names_it():
    with pytest.raises(ValueError, match="render_mode"):
        make(REACH, render_mode="png")


@pytest.mark.parametrize("env_id", IDS)
def test_negative_zero_noise_is_zero(env_id):
    """Fault: reset_noise_scale=-0.0 passed validation and failed at reset (uniform's
    high - low < 0)."""
    env = gym.make(env_id, reset_noise_scale=-0.0)
    stored = env.unwrapped.params.reset_noise_scale
    assert stored == 0.0 and np.copysign(1.0, stored) == 1.0
    check_episode(env, steps=20)


@pytest.mark.parametrize("name, value", [("reset_noise_scale", 1e308),
                                         ("reset_noise_scale", 1e4),
                                         ("reset_noise_scale", -1e-300)])
def test_noise_out_of_range_is_refused(name, value):
    """Fault: reset_noise_scale=1e308 failed at reset, >= 1e4 started outside
    observation_space."""
    with pytest.raises(ValueError) as excinfo:
        make(REACH, **{name: value})
    refusal(excinfo, name, value)


def test_cross_field_refusal_names_both_parameters_and_values():
    """The chain must fit the box: the refusal names n_particles, rest_length and box_size
    with their values."""
    with pytest.raises(ValueError) as excinfo:
        make(REACH, n_particles=11, rest_length=0.2)
    message = str(excinfo.value)
    for part in ("n_particles", "11", "rest_length", "0.2", "box_size"):
        assert part in message, message


# --- 8. accepted extremes that broke the promises ----------------------------------------------

@pytest.mark.parametrize("env_id, name, value", [
    (REACH, "box_size", 1e200),
    (REACH, "ctrl_cost_weight", 1e308),
    (BOUNCE, "ctrl_cost_weight", 1e308),
    (HOLD, "ctrl_cost_weight", 1e308),
    (BOUNCE, "target_height", 5e-324),
    (BOUNCE, "target_height", 1e-6),
    (REACH, "particle_mass", 1e308),
    (REACH, "particle_mass", 5e-324),
    (REACH, "reset_noise_scale", 1e4),
    (REACH, "max_force", 1e20),
    (REACH, "spring_stiffness", 1e300),
    (HOLD, "wind_force", 1e300),
])
def test_extremes_are_refused(env_id, name, value):
    """Fault: these were accepted and gave reward -inf or +inf, energy inf, observations outside
    observation_space or particles outside the box."""
    with pytest.raises(ValueError) as excinfo:
        make(env_id, **{name: value})
    refusal(excinfo, name, value)


def _edges(env_id):
    """(name, value) of every bounded real argument of the env at its lowest and highest
    accepted value (an open end nudged inside by one ulp; an open 0 by 1e-9)."""
    cases = []
    for field in arg_fields(env_id):
        meta = field.metadata["arg"]
        if meta.bounds is None:
            continue
        low, high, low_open, high_open = meta.bounds
        if low_open:
            low = 1e-9 if low == 0 else float(np.nextafter(low, np.inf))
        if high_open:
            high = float(np.nextafter(high, -np.inf))
        cases += [(field.name, low), (field.name, high)]
    return cases


def arg_fields(env_id):
    """The argument fields of the env (scene, env, task)."""
    batch = Batch(gym.spec(env_id).kwargs["task"], 1, {})
    return [f for part in (batch.scene_params, batch.env_params, batch.task_params)
            for f in dataclasses.fields(part) if "arg" in f.metadata]


# The other arguments an edge needs to be valid: a box that holds a long chain, a target that
# fits the box.
_NEEDS = {"rest_length": {"box_size": 1000.0, "n_particles": 2},
          "n_particles": {"rest_length": 1e-3},
          "target_height": {"box_size": 1000.0}, "start_height": {"box_size": 1000.0}}


@pytest.mark.parametrize("env_id", IDS)
def test_range_edges_keep_the_promises(env_id):
    """Every bounded real argument at each end of its documented range: 200 random steps with
    finite rewards and infos, observations inside observation_space, particles inside the
    walls."""
    edges = [({**_NEEDS.get(name, {}), name: value}) for name, value in _edges(env_id)]
    assert len(edges) >= 28
    # box_size has its own check: (0, 1000] per axis; ChainBounce's box must hold its
    # target_height of at least 1 mm
    tiny = 1e-3 if env_id == BOUNCE else 1e-6
    edges += [{"box_size": 1000.0}, {"box_size": (2.0, tiny)},
              {"box_size": tiny, "n_particles": 2, "rest_length": tiny / 10}]
    for kwargs in edges:
        env = gym.make(env_id, **fit_bounce(env_id, kwargs))
        try:
            check_episode(env, steps=200)
        except AssertionError as exc:
            raise AssertionError(f"{kwargs}: {exc}") from None


@pytest.mark.parametrize("env_id", IDS)
def test_strongest_forces_on_the_lightest_particles_stay_inside(env_id):
    """Fault: max_force=1e20 left particles up to 2 m outside the box with diverged=False. The
    largest accepted force on the lightest accepted particles, with the stiffest springs and a
    single substep of the least stable integrator."""
    for kwargs in ({"max_force": 1e4, "particle_mass": 1e-3},
                   {"max_force": 1e4, "particle_mass": 1e-3, "spring_stiffness": 1e8,
                    "integrator": "euler", "substeps": 1},
                   {"max_force": 1e4, "particle_mass": 1e-3, "box_size": 0.5,
                    "n_particles": 2, "rest_length": 0.1, "ctrl_dt": 10.0, "substeps": 1}):
        env = gym.make(env_id, **fit_bounce(env_id, kwargs))
        check_episode(env, steps=200)


@pytest.mark.parametrize("env_id", IDS)
def test_ranges_are_documented(env_id):
    """Every argument's row in the env's Arguments table states its range."""
    doc = gym.spec(env_id).kwargs["task"]
    module, name = doc.split(":")
    doc = getattr(__import__(module, fromlist=[name]), name).__doc__
    for f in arg_fields(env_id):
        row = next(line for line in doc.splitlines() if line.strip().startswith(f"| {f.name} "))
        assert f.metadata["arg"].range_text in row, row


# --- 10. smaller ---------------------------------------------------------------------------------

def test_unknown_reset_option_is_refused_naming_the_known_ones():
    """Fault: unknown reset(options=...) keys were silently ignored."""
    env = gym.make(REACH)
    env.reset(seed=1)
    before = state(env)
    with pytest.raises(ValueError, match="'target'") as excinfo:
        env.reset(options={"targt": [0.0, 1.0]})
    assert "targt" in str(excinfo.value)
    assert_same_state(before, state(env))


def test_bounce_refuses_every_option():
    """Fault: ChainBounce ignored all options."""
    env = gym.make(BOUNCE)
    env.reset(seed=1)
    before = state(env)
    with pytest.raises(ValueError, match="target"):
        env.reset(options={"target": [0.0, 1.0]})
    assert_same_state(before, state(env))
    env.reset(options={})  # no options is fine
    env.reset(options=None)


@pytest.mark.parametrize("options", [["target"], "target", 5, ("target", (0.0, 1.0))])
def test_options_that_are_not_a_dict_are_refused(options):
    env = gym.make(REACH)
    env.reset(seed=1)
    before = state(env)
    with pytest.raises(ValueError, match="options"):
        env.reset(options=options)
    assert_same_state(before, state(env))


@pytest.mark.parametrize("seed", [-1, 1.5, "1", [1], True])
def test_bad_seed_is_a_value_error_naming_it(seed):
    """A seed Gymnasium would refuse with its own error class is a ValueError naming seed, and
    changes nothing."""
    env = gym.make(REACH)
    env.reset(seed=1)
    before = state(env)
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=seed)
    assert_same_state(before, state(env))


def test_numpy_integer_seed_is_accepted():
    env = gym.make(REACH)
    a = env.reset(seed=np.int64(3))[0]
    b = env.reset(seed=3)[0]
    np.testing.assert_array_equal(a, b)


# complex actions were a fault: accepted with a ComplexWarning (imaginary part dropped)
@pytest.mark.parametrize("action", [np.zeros(8, dtype=complex), [1j] * 8, [0.5 + 0j] * 8,
                                    None, "0", [None] * 8, np.zeros(7), np.full(8, np.nan),
                                    np.zeros((1, 8)), {"a": 1}])
def test_bad_actions_are_refused_naming_action(action):
    env = gym.make(REACH)
    env.reset(seed=1)
    before = state(env)
    with pytest.raises((TypeError, ValueError), match="action"):
        env.step(action)
    assert_same_state(before, state(env))


def test_set_state_refuses_velocities_beyond_the_observation_bounds():
    """A state set faster than the speed limit would be returned outside observation_space
    (a diverged step returns the state before it)."""
    env = gym.make(REACH)
    env.reset(seed=1)
    x, v = env.unwrapped.get_state()
    limit = env.unwrapped.batch.speed_limit
    before = state(env)
    with pytest.raises(ValueError, match="v"):
        env.unwrapped.set_state(x, np.full_like(v, 2 * limit))
    assert_same_state(before, state(env))
    env.unwrapped.set_state(x, np.full_like(v, 0.5 * limit / np.sqrt(v.shape[1])))
    obs, *_ = env.step(np.zeros(env.action_space.shape))
    assert env.observation_space.contains(obs)


def test_sb3_step_none_is_a_clear_error():
    """Fault: the SB3 adapter's step(None) raised "step_wait() called without
    step_async(actions)"."""
    pytest.importorskip("stable_baselines3")
    from particle_gym.sb3 import make_vec_env

    venv = make_vec_env(REACH, n_envs=2, seed=0)
    venv.reset()
    with pytest.raises(ValueError, match="actions") as excinfo:
        venv.step(None)
    assert "None" in str(excinfo.value)
    # still usable
    venv.step(np.zeros((2, venv.action_space.shape[0]), dtype=np.float32))
    venv.close()


@pytest.mark.parametrize("env_id", [REACH, BOUNCE])  # ChainHold's wind never lets it lie still
def test_a_chain_lying_still_makes_resting_contacts_not_impacts(env_id):
    """Fault: a chain lying still reported every particle in every substep as a wall contact,
    with no way to tell those from impacts. The chain drops from its start height (impacts),
    then lies on the floor: resting contacts only, one per particle per substep."""
    env = gym.make(env_id, reset_noise_scale=0.0)
    env.reset(seed=0)
    physics = env.unwrapped.batch
    per_step = physics.system.model.num_particles * physics.substeps
    impacts = 0
    for _ in range(300):
        *_, info = env.step(np.zeros(env.action_space.shape))
        assert info["n_contacts"] == info["n_impacts"] + info["n_resting"]
        impacts += info["n_impacts"]
    assert impacts > 0  # the drop onto the floor
    assert (info["n_contacts"], info["n_impacts"], info["n_resting"]) == (per_step, 0, per_step)
