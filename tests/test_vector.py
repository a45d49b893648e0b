"""The native vector envs, pinned to N single envs through the public API.

The reference for ``gym.make_vec(env_id, num_envs=N)`` is N envs ``gym.make(env_id)`` reset with
seeds s, s+1, ..., s+N-1 and fed the same actions, with Gymnasium's autoreset semantics written
out here step by step:

* NEXT_STEP: the step after an episode ended resets that env instead (reward 0, not terminated,
  not truncated; the info is the reset's).
* SAME_STEP: the ending step returns the next episode's first observation and the reset's info;
  the last observation and the step's info go to ``final_obs`` / ``final_info``.

Everything must agree bitwise: observations, rewards, flags and every info value, with the info
in Gymnasium's vector form (``key`` -> array over envs, ``_key`` -> mask of the envs that have it).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from bits import same_bits
from gymnasium.envs.registration import load_env_creator
from gymnasium.vector import AutoresetMode

import particle_gym

ENV_IDS = list(particle_gym.ENVS)
REACH = "particle_gym/ChainReach-v0"
MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP]


# --- helpers -----------------------------------------------------------------------------------


def assert_vector_info_carries(vec_info: dict, env_index: int, single_info: dict,
                               skip=("final_obs", "final_info")) -> None:
    """``vec_info`` (vector form) holds exactly ``single_info``'s keys for env ``env_index``,
    with bitwise equal values; every other key is masked out for that env."""
    for key, value in single_info.items():
        assert key in vec_info and f"_{key}" in vec_info, key
        mask = vec_info[f"_{key}"]
        assert mask.dtype == np.bool_ and mask[env_index], key
        assert same_bits(vec_info[key][env_index], value), (key, vec_info[key][env_index], value)
    for key in vec_info:
        if key.startswith("_") or key in single_info or key in skip:
            continue
        assert not vec_info[f"_{key}"][env_index], f"{key} present for env {env_index}"


def assert_vector_form(vec_info: dict, num_envs: int) -> None:
    for key, value in vec_info.items():
        if key.startswith("_"):
            assert key[1:] in vec_info, key
            assert value.dtype == np.bool_ and value.shape == (num_envs,), key
        elif key == "final_info":
            assert_vector_form(value, num_envs)
        else:
            assert f"_{key}" in vec_info, key
            assert len(value) == num_envs, key


class Reference:
    """N single envs (``gym.make``) driven with Gymnasium's autoreset semantics."""

    def __init__(self, env_id, num_envs, mode, **kwargs):
        self.envs = [gym.make(env_id, **kwargs) for _ in range(num_envs)]
        self.mode = mode
        self.needs_reset = [False] * num_envs
        self.n_terminated = self.n_truncated = 0
        self.end_steps = set()  # (env, step) of every episode end
        self.t = 0

    def reset(self, seed):
        self.needs_reset = [False] * len(self.envs)
        return [env.reset(seed=seed + i) for i, env in enumerate(self.envs)]

    def step(self, actions):
        """Per env: (obs, reward, terminated, truncated, info, final) where final is None or
        (final_obs, final_info) in SAME_STEP mode."""
        out = []
        self.t += 1
        for i, env in enumerate(self.envs):
            final = None
            if self.mode == AutoresetMode.NEXT_STEP and self.needs_reset[i]:
                obs, info = env.reset()
                reward, terminated, truncated = 0.0, False, False
            else:
                obs, reward, terminated, truncated, info = env.step(actions[i])
                self.n_terminated += terminated
                self.n_truncated += truncated and not terminated
                if terminated or truncated:
                    self.end_steps.add((i, self.t))
                if self.mode == AutoresetMode.SAME_STEP and (terminated or truncated):
                    final = (obs, info)
                    obs, info = env.reset()
            self.needs_reset[i] = terminated or truncated
            out.append((obs, reward, terminated, truncated, info, final))
        return out


def assert_matches_reference(vec_step, ref_step, mode) -> None:
    obs, rewards, terminated, truncated, info = vec_step
    num_envs = len(ref_step)
    assert obs.shape[0] == rewards.shape[0] == num_envs
    assert terminated.dtype == truncated.dtype == np.bool_
    assert_vector_form(info, num_envs)
    for i, (r_obs, r_reward, r_term, r_trunc, r_info, r_final) in enumerate(ref_step):
        assert same_bits(obs[i], r_obs), i
        assert same_bits(rewards[i], np.float64(r_reward)), (i, rewards[i], r_reward)
        assert bool(terminated[i]) == r_term and bool(truncated[i]) == r_trunc, i
        assert_vector_info_carries(info, i, r_info)
        if mode == AutoresetMode.SAME_STEP:
            has_final = "_final_obs" in info and bool(info["_final_obs"][i])
            assert has_final == (r_final is not None), i
            if r_final is not None:
                assert info["_final_info"][i]
                assert same_bits(info["final_obs"][i], r_final[0])
                assert_vector_info_carries(info["final_info"], i, r_final[1], skip=())
        else:
            assert "final_obs" not in info and "final_info" not in info


def run_against_reference(env_id, num_envs, mode, max_episode_steps, n_steps, seed=100,
                          action_scale=1.0, **kwargs):
    vec = gym.make_vec(env_id, num_envs=num_envs, autoreset_mode=mode,
                       max_episode_steps=max_episode_steps, **kwargs)
    ref = Reference(env_id, num_envs, mode, max_episode_steps=max_episode_steps, **kwargs)
    obs, info = vec.reset(seed=seed)
    for i, (r_obs, r_info) in enumerate(ref.reset(seed)):
        assert same_bits(obs[i], r_obs)
        assert_vector_info_carries(info, i, r_info)
    rng = np.random.default_rng(seed)
    for _ in range(n_steps):
        actions = rng.uniform(-action_scale, action_scale, vec.action_space.shape)
        assert_matches_reference(vec.step(actions), ref.step(actions), mode)
    vec.close()
    return ref


# --- construction ------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_make_vec_returns_the_native_vector_env(env_id):
    vec = gym.make_vec(env_id, num_envs=3)
    native = load_env_creator(gym.spec(env_id).vector_entry_point)
    assert type(vec) is native
    assert isinstance(vec, gym.vector.VectorEnv)
    assert not isinstance(vec, (gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv))
    assert type(vec).__name__.endswith("VectorEnv")
    assert vec.num_envs == 3
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    single = gym.make(env_id)
    assert vec.single_observation_space == single.observation_space
    assert vec.single_action_space == single.action_space
    assert vec.action_space.shape == (3, *single.action_space.shape)
    assert vec.observation_space.shape == (3, *single.observation_space.shape)


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, "SameStep", AutoresetMode.NEXT_STEP,
                                  "NextStep"])
def test_autoreset_mode_is_declared_in_metadata(mode):
    vec = gym.make_vec(REACH, num_envs=2, autoreset_mode=mode)
    assert isinstance(vec.metadata["autoreset_mode"], AutoresetMode)
    assert vec.metadata["autoreset_mode"] == AutoresetMode(mode)


@pytest.mark.parametrize("mode", ["sometimes", 2])
def test_unsupported_autoreset_mode_raises(mode):
    with pytest.raises(ValueError, match="autoreset_mode"):
        gym.make_vec(REACH, num_envs=2, autoreset_mode=mode)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize(("name", "value"), [("n_particles", 1), ("restitution", 1.5),
                                             ("integrator", "foo"), ("stiffness", 100.0),
                                             ("num_envs", 0), ("max_episode_steps", 0),
                                             ("parallel", "yes"), ("parallel", 1)])
def test_invalid_argument_raises_value_error_naming_it(env_id, name, value):
    kwargs = {"num_envs": 2, name: value}
    with pytest.raises(ValueError, match=name):
        gym.make_vec(env_id, **kwargs)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_vector_env_takes_the_single_env_arguments(env_id):
    kwargs = dict(n_particles=6, actuated="head", integrator="midpoint", substeps=7)
    vec = gym.make_vec(env_id, num_envs=2, **kwargs)
    single = gym.make(env_id, **kwargs)
    assert vec.single_action_space == single.action_space
    assert vec.single_observation_space == single.observation_space
    assert vec.metadata["render_fps"] == single.metadata["render_fps"]


# --- N single envs, bitwise, through episode ends -------------------------------------------------

# Episode-end cases, each for every id: short time limits only (truncations at 7 steps);
# a setting where episodes blow up at random times (rk4 stiff springs near its stability limit
# is stable; semi-implicit Euler at h omega = 1.98 is on its limit 2: terminations by divergence,
# which also exercises the state restore); and for ChainReach terminations by success.
CASES = {
    "time_limit": {},
    "diverging": dict(spring_stiffness=1e4, restitution=1.0, max_force=50.0,
                      integrator="semi_implicit_euler", substeps=16),
}
REACH_SUCCESS = dict(success_radius=0.6)


def _cases():
    for env_id in ENV_IDS:
        for name, kwargs in CASES.items():
            yield env_id, name, kwargs
    yield REACH, "success", REACH_SUCCESS


CASE_PARAMS = list(_cases())


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize(("env_id", "case", "kwargs"), CASE_PARAMS,
                         ids=[f"{c[0].split('/')[1]}-{c[1]}" for c in CASE_PARAMS])
def test_vector_env_reproduces_single_envs_bitwise(env_id, case, kwargs, mode):
    num_envs, max_episode_steps, n_steps = 5, 7, 40
    ref = run_against_reference(env_id, num_envs, mode, max_episode_steps, n_steps, **kwargs)
    print(f"{env_id} {case} {mode.value}: {ref.n_terminated} terminated, "
          f"{ref.n_truncated} truncated episodes")
    # the case really exercises what it is named for, at different times in different envs
    assert ref.n_truncated > 0
    assert len({i for i, _ in ref.end_steps}) == num_envs
    if case != "time_limit":
        # episodes end by termination, so the envs fall out of step: some step ends the
        # episodes of some envs but not of the others
        assert ref.n_terminated > 0
        steps = {t for _, t in ref.end_steps}
        assert any(0 < sum(t == u for _, u in ref.end_steps) < num_envs for t in steps)


@pytest.mark.parametrize("parallel", ["auto", False])
@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
def test_threaded_batch_reproduces_single_envs_bitwise(mode, parallel):
    """A batch large enough to be stepped by threads (80 envs: a block of 64 lanes and a padded
    one), with the threads and without them."""
    run_against_reference(REACH, 80, mode, max_episode_steps=4, n_steps=9, parallel=parallel)


def test_parallel_argument_chooses_the_threads():
    assert gym.make_vec(REACH, num_envs=256).unwrapped.batch.parallel
    assert not gym.make_vec(REACH, num_envs=256, parallel=False).unwrapped.batch.parallel
    assert gym.make_vec(REACH, num_envs=2, parallel=True).unwrapped.batch.parallel
    assert not gym.make_vec(REACH, num_envs=2).unwrapped.batch.parallel


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_with_seed_reproduces(env_id):
    vec = gym.make_vec(env_id, num_envs=3, max_episode_steps=5)

    def run():
        results = [vec.reset(seed=42)[0]]
        rng = np.random.default_rng(0)
        for _ in range(12):
            obs, rewards, *_ = vec.step(rng.uniform(-1, 1, vec.action_space.shape))
            results += [obs, rewards]
        return results

    first = run()
    vec.reset(seed=7)
    for a, b in zip(first, run(), strict=True):
        assert same_bits(a, b)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_seed_list_gives_each_env_its_seed(env_id):
    vec = gym.make_vec(env_id, num_envs=3)
    obs, _ = vec.reset(seed=[5, 9, 2])
    for i, seed in enumerate([5, 9, 2]):
        assert same_bits(obs[i], gym.make(env_id).reset(seed=seed)[0])


# --- truncation, infos, fresh resets ------------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_truncation_at_the_registered_max_episode_steps(env_id):
    limit = gym.spec(env_id).max_episode_steps
    vec = gym.make_vec(env_id, num_envs=2)  # make_vec passes the registered limit
    vec.reset(seed=0)
    zero = np.zeros(vec.action_space.shape)
    for t in range(1, limit + 1):
        _, _, terminated, truncated, _ = vec.step(zero)
        assert not terminated.any()
        assert truncated.all() == (t == limit) and truncated.any() == (t == limit), t
    obs, rewards, terminated, truncated, _ = vec.step(zero)  # NEXT_STEP: the reset step
    assert not (terminated.any() or truncated.any()) and np.all(rewards == 0.0)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_truncation_at_a_given_max_episode_steps(env_id, mode):
    vec = gym.make_vec(env_id, num_envs=3, max_episode_steps=4, autoreset_mode=mode)
    vec.reset(seed=1)
    zero = np.zeros(vec.action_space.shape)
    flags = []
    for _ in range(10):
        _, _, terminated, truncated, info = vec.step(zero)
        assert not terminated.any()
        flags.append(bool(truncated.all()) if truncated.any() else False)
        if mode == AutoresetMode.SAME_STEP and truncated.any():
            assert info["_final_obs"].all() and info["_final_info"].all()
    # NEXT_STEP: steps 4 and 9 truncate (step 5 is the reset); SAME_STEP: steps 4 and 8
    expected = [4, 9] if mode == AutoresetMode.NEXT_STEP else [4, 8]
    assert [t + 1 for t, f in enumerate(flags) if f] == expected


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_infos_are_in_vector_form_with_the_single_env_keys(env_id):
    vec = gym.make_vec(env_id, num_envs=4)
    single = gym.make(env_id)
    _, reset_info = vec.reset(seed=0)
    _, single_reset_info = single.reset(seed=0)
    _, *_, info = vec.step(np.zeros(vec.action_space.shape))
    _, *_, single_info = single.step(np.zeros(single.action_space.shape))
    for vec_info, one in ((reset_info, single_reset_info), (info, single_info)):
        assert_vector_form(vec_info, 4)
        assert set(one) <= set(vec_info)
        for key in one:
            assert vec_info[f"_{key}"].all()
            assert np.asarray(vec_info[key]).shape == (4,)
    for key in ("energy", "n_contacts", "n_impacts", "n_resting", "n_fixes", "diverged"):
        assert key in info


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_each_reset_draws_a_fresh_state(env_id, mode):
    vec = gym.make_vec(env_id, num_envs=2, max_episode_steps=3, autoreset_mode=mode)
    obs, _ = vec.reset(seed=0)
    episode_starts = [obs.copy()]
    zero = np.zeros(vec.action_space.shape)
    ended_last_step = np.zeros(2, dtype=np.bool_)
    for _ in range(12):
        obs, _, terminated, truncated, _ = vec.step(zero)
        ended = terminated | truncated
        # the new episode's first observation: NEXT_STEP returns it on the step after the
        # end, SAME_STEP on the ending step itself
        starts = ended_last_step if mode == AutoresetMode.NEXT_STEP else ended
        assert starts.all() or not starts.any()  # both envs keep in step here
        if starts.all():
            episode_starts.append(obs.copy())
        ended_last_step = ended
    assert len(episode_starts) >= 3
    for env_index in range(2):
        starts = [s[env_index] for s in episode_starts]
        for i in range(len(starts)):
            for j in range(i):
                assert not np.array_equal(starts[i], starts[j])
    # an explicit reset without a seed continues each env's stream: new states again
    again, _ = vec.reset()
    for s in episode_starts:
        assert not np.array_equal(again[0], s[0]) and not np.array_equal(again[1], s[1])


# --- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_actions_raise_and_change_nothing(env_id):
    vecs = [gym.make_vec(env_id, num_envs=3, max_episode_steps=5) for _ in range(2)]
    rng = np.random.default_rng(0)
    first = rng.uniform(-1, 1, vecs[0].action_space.shape)
    for vec in vecs:
        vec.reset(seed=3)
        vec.step(first)
    vec, twin = vecs
    n = vec.single_action_space.shape[0]
    nan = np.zeros((3, n))
    nan[1, 0] = np.nan
    states = [vec.get_state(i) for i in range(3)]
    for bad in (nan, np.full((3, n), np.inf), np.zeros((2, n)), np.zeros((3, n + 1)),
                np.zeros(n), np.zeros((3, n, 1))):
        with pytest.raises(ValueError, match="action"):
            vec.step(bad)
        for i in range(3):
            for a, b in zip(vec.get_state(i), states[i], strict=True):
                assert same_bits(a, b)
    for _ in range(6):  # through the time limit: a refused step must not count
        actions = rng.uniform(-1, 1, vec.action_space.shape)
        for a, b in zip(vec.step(actions)[:4], twin.step(actions)[:4], strict=True):
            assert same_bits(a, b)


def test_reach_reset_target_option_applies_to_every_env():
    vec = gym.make_vec(REACH, num_envs=3)
    obs, _ = vec.reset(seed=0, options={"target": [0.3, 1.2]})
    single = gym.make(REACH)
    for i in range(3):
        assert same_bits(obs[i], single.reset(seed=i, options={"target": [0.3, 1.2]})[0])
    with pytest.raises(ValueError, match="target"):
        vec.reset(options={"target": [0.3, -1.0]})


def test_refused_seeded_reset_keeps_the_random_streams():
    vec, twin = (gym.make_vec(REACH, num_envs=2) for _ in range(2))
    vec.reset(seed=1)
    twin.reset(seed=1)
    with pytest.raises(ValueError, match="target"):
        vec.reset(seed=5, options={"target": [9.0, 9.0]})
    assert same_bits(vec.reset()[0], twin.reset()[0])
