"""Faults of the native vector env found by hardening reviews, one test each.

Each test pins one fault: a refused call changes nothing (validate everything, then write),
negative indices address the env they count back to (its energy budget included), a state no
step could return is refused, and a bad index is a ``ValueError`` naming ``env_index``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from bits import same_bits

import particle_gym  # noqa: F401  (registers the ids)

REACH = "particle_gym/ChainReach-v0"
NUM_ENVS = 4


def make(**kwargs):
    vec = gym.make_vec(REACH, num_envs=NUM_ENVS, max_episode_steps=50, **kwargs)
    vec.reset(seed=5)
    return vec


def states(vec):
    return [vec.get_state(i) for i in range(vec.num_envs)]


def assert_same_states(a, b):
    for (xa, va), (xb, vb) in zip(a, b, strict=True):
        assert same_bits(xa, xb) and same_bits(va, vb)


def run(vec, n_steps=5):
    """The results of ``n_steps`` steps with fixed random actions."""
    rng = np.random.default_rng(1)
    return [vec.step(rng.uniform(-1, 1, vec.action_space.shape))[:4] for _ in range(n_steps)]


def assert_same_runs(a, b):
    for step_a, step_b in zip(a, b, strict=True):
        for x, y in zip(step_a, step_b, strict=True):
            assert same_bits(x, y)


# --- refused calls change nothing ----------------------------------------------------------------

def test_refused_seed_list_reseeds_no_env():
    """reset(seed=[100, 101, -1, 103]) is refused before envs 0 and 1 are reseeded."""
    vec, twin = make(), make()
    seeds = vec.np_random_seed
    before = states(vec)
    with pytest.raises(ValueError, match="seed"):
        vec.reset(seed=[100, 101, -1, 103])
    assert vec.np_random_seed == seeds
    assert_same_states(states(vec), before)
    # the random streams are untouched: an unseeded reset draws what the twin's draws
    assert same_bits(vec.reset()[0], twin.reset()[0])
    assert_same_runs(run(vec), run(twin))


def test_refused_set_state_with_a_slice_writes_no_env():
    """set_state(slice(1, 3), x, v) is refused (a TypeError, as for any non-integer index, and
    a ValueError naming env_index) before envs 1 and 2 are written."""
    vec = make()
    before = states(vec)
    x, v = vec.get_state(0)
    with pytest.raises(TypeError, match="env_index"):
        vec.set_state(slice(1, 3), x + 0.01, v)
    with pytest.raises(ValueError, match="env_index"):
        vec.set_state(slice(1, 3), x + 0.01, v)
    assert_same_states(states(vec), before)


# --- negative indices, too-fast states -----------------------------------------------------------

def lifted_state(vec, env_index):
    """A state of env ``env_index`` with far more energy than its reset: the chain raised to
    near the top of the box (potential energy m g h) and moving at a third of the speed limit."""
    batch = vec.unwrapped.batch
    x, v = vec.get_state(env_index)
    lower, upper = batch.scene.lower, batch.scene.upper
    x = x.copy()
    x[:, 1] = upper[1] - 0.05 * (upper[1] - lower[1])
    v = np.zeros_like(v)
    v[:, 0] = batch.speed_limit / 3.0
    return x, v


def test_set_state_with_a_negative_index_restarts_that_envs_energy_budget():
    """set_state(-1, ...) is set_state(num_envs - 1, ...), energy budget included: with a stale
    budget (the reset's energy) the next normal step would call the state diverged."""
    vec, twin = make(), make()
    reset_energy = vec.reset(seed=5)[1]["energy"][-1]
    twin.reset(seed=5)
    x, v = lifted_state(vec, -1)
    vec.set_state(-1, x, v)
    twin.set_state(NUM_ENVS - 1, x, v)
    zero = np.zeros(vec.action_space.shape)
    _, _, terminated, _, info = vec.step(zero)
    # the premise: the new state's energy is far beyond what the old budget allows
    slack = vec.unwrapped.batch.task.energy_slack()
    assert info["energy"][-1] > 2.0 * reset_energy + slack
    assert not info["diverged"][-1] and not terminated[-1]
    twin.step(zero)
    assert_same_states(states(vec), states(twin))
    assert_same_runs(run(vec), run(twin))


def test_set_state_refuses_a_speed_above_the_divergence_bound():
    """A particle faster than speed_limit (|v_i|, as the divergence guard measures it) is refused:
    the guard calls such a state diverged, and a diverged step rolls back to it, so the next
    observation could be outside observation_space (whose velocity bound is speed_limit)."""
    vec = make()
    limit = vec.unwrapped.batch.speed_limit
    before = states(vec)
    x, v = vec.get_state(1)
    along_x = np.zeros_like(v)
    along_x[2, 0] = 1.01 * limit
    diagonal = np.zeros_like(v)
    diagonal[0] = 0.8 * limit  # each component inside the bound, the speed 1.13 limit
    for fast in (along_x, -along_x, diagonal):
        with pytest.raises(ValueError, match="speed_limit"):
            vec.set_state(1, x, fast)
    assert_same_states(states(vec), before)


def test_the_single_env_refuses_the_same_too_fast_state():
    env = gym.make(REACH).unwrapped
    env.reset(seed=0)
    x, v = env.get_state()
    fast = np.zeros_like(v)
    fast[1, 0] = 1.01 * env.batch.speed_limit
    with pytest.raises(ValueError, match="speed_limit"):
        env.set_state(x, fast)
    assert same_bits(env.get_state()[1], v)


def test_a_state_just_inside_the_speed_bound_is_accepted_and_observed_inside_the_space():
    vec = make()
    limit = vec.unwrapped.batch.speed_limit
    x, v = vec.get_state(2)
    v = np.zeros_like(v)
    v[:, 0] = 0.999 * limit
    vec.set_state(2, x, v)
    assert same_bits(vec.get_state(2)[1], v)
    for obs, *_ in run(vec, 3):
        for row in obs:
            assert row in vec.single_observation_space


# --- bad indices ---------------------------------------------------------------------------------

@pytest.mark.parametrize("env_index", [NUM_ENVS, -NUM_ENVS - 1, 100, 1.0, "1", None,
                                       np.array([0]), True],
                         ids=["num_envs", "-num_envs-1", "100", "float", "str", "None",
                              "array", "bool"])
def test_bad_env_index_raises_value_error_naming_it(env_index):
    vec = make()
    before = states(vec)
    x, v = vec.get_state(0)
    for call in (lambda: vec.get_state(env_index), lambda: vec.set_state(env_index, x, v)):
        with pytest.raises(ValueError, match="env_index") as caught:
            call()
        assert not isinstance(caught.value, IndexError)
        assert str(NUM_ENVS - 1) in str(caught.value)  # the valid range
    assert_same_states(states(vec), before)


def test_valid_env_indices_count_from_either_end():
    vec = make()
    for i in range(NUM_ENVS):
        for index in (i, i - NUM_ENVS, np.int64(i)):
            for a, b in zip(vec.get_state(index), vec.get_state(i), strict=True):
                assert same_bits(a, b)
