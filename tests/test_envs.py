"""The single chain envs, through the public API only.

Everything here goes through ``gym.make``, ``reset``, ``step`` and ``env.unwrapped.get_state`` /
``set_state``, for every registered id (``particle_gym.ENVS``). The physics is pinned to things
written independently in this file: the chain ODE of the handout (damped springs between
neighbours, gravity along -y, viscous drag ``f = -k_drag v``) integrated by
``scipy.integrate.solve_ivp`` (DOP853, rtol = atol = 1e-12), the closed form of a free fall with
linear drag, and the energy ``KE + m g y + 1/2 k_s (|l| - r)^2``.
"""

from __future__ import annotations

import functools
import math
import pickle
import types
import warnings

import gymnasium as gym
import numpy as np
import pytest
from bits import same_bits
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from scipy.integrate import solve_ivp
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import particle_gym

ENV_IDS = list(particle_gym.ENVS)
# the tasks whose scene is the plain chain of the ODE written here (ChainHold adds a wind)
CHAIN_IDS = ["particle_gym/ChainReach-v0", "particle_gym/ChainBounce-v0"]
REACH = "particle_gym/ChainReach-v0"


# --- helpers -----------------------------------------------------------------------------------


def assert_same_info(info_a: dict, info_b: dict) -> None:
    assert list(info_a) == list(info_b)
    for key in info_a:
        assert same_bits(info_a[key], info_b[key]), (key, info_a[key], info_b[key])


def assert_same_step(step_a, step_b) -> None:
    """Two ``step`` (5-tuple) or ``reset`` (2-tuple) results, bitwise."""
    assert len(step_a) == len(step_b)
    for a, b in zip(step_a[:-1], step_b[:-1], strict=True):
        assert same_bits(a, b), (a, b)
    assert_same_info(step_a[-1], step_b[-1])


def rollout(env, seed, n_steps, action_seed=0, low=-1.0, high=1.0):
    """Reset with ``seed``, then ``n_steps`` random actions, resetting (without seed) whenever
    an episode ends. Returns the list of every reset and step result."""
    rng = np.random.default_rng(action_seed)
    results = [env.reset(seed=seed)]
    for _ in range(n_steps):
        result = env.step(rng.uniform(low, high, env.action_space.shape))
        results.append(result)
        if result[2] or result[3]:
            results.append(env.reset())
    return results


def get_state(env):
    return env.unwrapped.get_state()


def assert_state_equal(state_a, state_b) -> None:
    for a, b in zip(state_a, state_b, strict=True):
        assert same_bits(a, b)


def params(env):
    """The env's arguments with their values in use (the params dataclass)."""
    return env.unwrapped.params


def box_bounds(p):
    """(lower, upper) (d,) of the box: [-w/2, w/2] on x (and z), [0, h] on y."""
    size = np.asarray(p.box_size, dtype=np.float64)
    lower, upper = -size / 2.0, size / 2.0
    lower[1], upper[1] = 0.0, size[1]
    return lower, upper


def chain_accelerations(x, v, p):
    """a = f/m (n, d) of the chain at (x, v) with zero control, from the handout's force laws:
    gravity m g along -y; drag -k_drag v; damped spring between neighbours a = i, b = i + 1,
    l = x_a - x_b: f_a = -[k_s(|l| - r) + k_d (l_dot . l)/|l|] l/|l|, f_b = -f_a."""
    f = -p.drag * v
    f[:, 1] -= p.particle_mass * p.gravity
    bond = x[:-1] - x[1:]  # l
    bond_rate = v[:-1] - v[1:]  # l_dot
    length = np.linalg.norm(bond, axis=1)
    magnitude = (p.spring_stiffness * (length - p.rest_length)
                 + p.spring_damping * np.sum(bond_rate * bond, axis=1) / length)
    f_a = -magnitude[:, None] * bond / length[:, None]
    f[:-1] += f_a
    f[1:] -= f_a
    return f / p.particle_mass


def chain_energy(x, v, p) -> float:
    """J: kinetic + gravitational (zero at the floor y = 0) + spring potential."""
    kinetic = 0.5 * p.particle_mass * np.sum(v ** 2)
    gravitational = p.particle_mass * p.gravity * np.sum(x[:, 1])
    length = np.linalg.norm(x[:-1] - x[1:], axis=1)
    spring = 0.5 * p.spring_stiffness * np.sum((length - p.rest_length) ** 2)
    return float(kinetic + gravitational + spring)


def mid_air_state(p, height, seed):
    """A chain near the straight rest shape at ``height``, stretched and moving a little:
    positions +-0.05 m, velocities +-0.5 m/s of uniform noise (seeded)."""
    rng = np.random.default_rng(seed)
    n, d = p.n_particles, p.dim
    x = np.zeros((n, d))
    x[:, 0] = (np.arange(n) - (n - 1) / 2.0) * p.rest_length
    x[:, 1] = height
    x += rng.uniform(-0.05, 0.05, x.shape)
    v = rng.uniform(-0.5, 0.5, x.shape)
    return x, v


# --- checkers ----------------------------------------------------------------------------------

# Each config exercises another shape of the spaces: the default, more particles pushed at the
# head only, and a 3-d chain (box_size given: the default box is 2-d, see test_dim3_defaults).
CHECK_CONFIGS = {
    "default": {},
    "head_6": {"actuated": "head", "n_particles": 6},
    "dim3": {"dim": 3, "box_size": (2.0, 2.0, 2.0)},
}


@pytest.mark.parametrize("config", list(CHECK_CONFIGS))
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env_passes_without_warnings(env_id, config):
    env = gym.make(env_id, **CHECK_CONFIGS[config])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # rendering is tested in tests/test_rendering.py (its "human" mode opens a window)
        gymnasium_check_env(env.unwrapped, skip_render_check=True)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("config", list(CHECK_CONFIGS))
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_check_env_passes_without_warnings(env_id, config):
    env = gym.make(env_id, **CHECK_CONFIGS[config])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env, warn=True)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_plain_use_emits_no_warning(env_id):
    """gym.make's PassiveEnvChecker inspects the first reset and step."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id)
        rollout(env, seed=0, n_steps=5)
        env.close()
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_dim3_defaults(env_id):
    env = gym.make(env_id, dim=3)
    obs, _ = env.reset(seed=0)
    assert env.unwrapped.get_state()[0].shape == (params(env).n_particles, 3)
    assert env.observation_space.contains(obs)


# --- seeding -----------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_and_actions_give_the_same_trajectory_bitwise(env_id):
    # short episodes, so the comparison runs through resets that continue the seeded stream
    runs = [rollout(gym.make(env_id, max_episode_steps=15), seed=123, n_steps=60)
            for _ in range(2)]
    assert len(runs[0]) == len(runs[1]) > 60
    for a, b in zip(*runs, strict=True):
        assert_same_step(a, b)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_reset_with_seed_reproduces_whatever_came_before(env_id):
    env = gym.make(env_id, max_episode_steps=15)
    first = rollout(env, seed=7, n_steps=40)
    rollout(env, seed=99, n_steps=23, action_seed=5)  # something else in between
    again = rollout(env, seed=7, n_steps=40)
    for a, b in zip(first, again, strict=True):
        assert_same_step(a, b)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_different_seeds_differ(env_id):
    env = gym.make(env_id)
    obs_a, _ = env.reset(seed=0)
    state_a = get_state(env)
    obs_b, _ = env.reset(seed=1)
    state_b = get_state(env)
    assert not np.array_equal(obs_a, obs_b)
    assert not np.array_equal(state_a[0], state_b[0])
    assert not np.array_equal(state_a[1], state_b[1])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_each_reset_draws_a_fresh_state(env_id):
    env = gym.make(env_id)
    firsts = [env.reset(seed=3)[0]] + [env.reset()[0] for _ in range(3)]
    for i in range(len(firsts)):
        for j in range(i):
            assert not np.array_equal(firsts[i], firsts[j])


# --- bad input ---------------------------------------------------------------------------------

def _bad_actions(n):
    """name -> a bad action for an action space of shape (n,)."""
    def with_entry(value):
        a = np.zeros(n)
        a[n // 2] = value
        return a

    return {
        "nan": with_entry(np.nan),
        "inf": with_entry(np.inf),
        "-inf": with_entry(-np.inf),
        "all_nan": np.full(n, np.nan),
        "inf_minus_inf": np.concatenate([[np.inf, -np.inf], np.zeros(n - 2)]),
        "one_too_long": np.zeros(n + 1),
        "one_too_short": np.zeros(n - 1),
        "scalar": np.float64(0.5),
        "empty": np.zeros(0),
        "column": np.zeros((n, 1)),
        "row_batch": np.zeros((1, n)),
        "two_rows": np.zeros((2, n)),
    }


BAD_ACTION_NAMES = list(_bad_actions(8))


def _twins(env_id, seed=5, steps=3, **kwargs):
    """Two envs made and driven identically: one to receive bad input, one to compare with."""
    envs = [gym.make(env_id, **kwargs) for _ in range(2)]
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, envs[0].action_space.shape) for _ in range(steps)]
    for env in envs:
        env.reset(seed=seed)
        for a in actions:
            env.step(a)
    return envs


def _assert_twins_continue_alike(env, twin, steps=4, action_seed=1):
    rng = np.random.default_rng(action_seed)
    for _ in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape)
        assert_same_step(env.step(a), twin.step(a))
    assert_state_equal(get_state(env), get_state(twin))


@pytest.mark.parametrize("bad", BAD_ACTION_NAMES)
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_action_raises_value_error_and_changes_nothing(env_id, bad):
    # max_episode_steps=6: a bad step that counted towards the time limit would truncate the
    # bad-input env one step before its twin
    env, twin = _twins(env_id, max_episode_steps=6)
    action = _bad_actions(env.action_space.shape[0])[bad]
    before = get_state(env)
    with pytest.raises(ValueError, match="action"):
        env.step(action)
    assert_state_equal(get_state(env), before)
    _assert_twins_continue_alike(env, twin, steps=3)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_out_of_range_actions_are_clipped(env_id):
    envs = _twins(env_id)
    n = envs[0].action_space.shape[0]
    rng = np.random.default_rng(2)
    wild = rng.uniform(-8.0, 8.0, n)
    wild[:2] = (5.0, -1e300)
    pairs = [(np.full(n, 5.0), np.ones(n)), (np.full(n, -7.0), -np.ones(n)),
             (wild, np.clip(wild, -1.0, 1.0))]
    for big, clipped in pairs:
        assert_same_step(envs[0].step(big), envs[1].step(clipped))
    # the action matters at all (else the comparison above would be empty)
    moved = [env.step(a)[0] for env, a in zip(envs, (np.ones(n), np.zeros(n)), strict=True)]
    assert not np.array_equal(*moved)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_huge_actions_are_handled_without_runtime_warning(env_id):
    envs = _twins(env_id)
    n = envs[0].action_space.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert_same_step(envs[0].step(np.full(n, 1e308)), envs[1].step(np.ones(n)))
        with pytest.raises(ValueError, match="action"):
            envs[0].step(np.concatenate([[np.inf, -np.inf], np.zeros(n - 2)]))


def _common_bad_kwargs():
    nan, inf = math.nan, math.inf
    return [
        # (argument, value, a token the message must contain (default: repr(value)))
        ("n_particles", 1, None), ("n_particles", 0, None), ("n_particles", 2.5, None),
        ("n_particles", True, None),
        ("dim", 1, None), ("dim", 4, None),
        ("particle_mass", -1.0, None), ("particle_mass", 0.0, None), ("particle_mass", nan, None),
        ("spring_stiffness", -1.0, None), ("spring_stiffness", inf, None),
        ("spring_stiffness", "stiff", None),
        ("spring_damping", -0.1, None),
        ("rest_length", 0.0, None), ("rest_length", -0.2, None),
        ("gravity", nan, None),
        ("drag", -0.05, None),
        ("restitution", 1.5, None), ("restitution", -0.1, None),
        ("rest_speed", -0.5, None), ("rest_speed", nan, None),
        # the default chain is 3 x 0.2 = 0.6 m long: it cannot lie straight in a 0.5 m box
        ("box_size", (0.5, 2.0), "0.5"),
        ("box_size", (2.0, -1.0), None), ("box_size", (2.0,), None), ("box_size", "big", None),
        ("box_size", (2.0, nan), None),
        ("ctrl_dt", 0.0, None), ("ctrl_dt", -0.05, None), ("ctrl_dt", inf, None),
        ("substeps", 0, None), ("substeps", -3, None), ("substeps", 2.5, None),
        ("integrator", "foo", None), ("integrator", None, None),
        ("max_force", -1.0, None), ("max_force", nan, None),
        ("actuated", "tail", None),
        ("reset_noise_scale", -0.01, None),
        ("render_mode", "foo", None),
    ]


TASK_BAD_KWARGS = {
    "particle_gym/ChainReach-v0": [
        ("success_radius", 0.0, None), ("success_radius", -0.1, None),
        ("ctrl_cost_weight", -1.0, None)],
    "particle_gym/ChainBounce-v0": [
        ("target_height", 0.0, None), ("target_height", 2.5, None),
        ("start_height", -0.1, None), ("start_height", 2.5, None),
        ("ctrl_cost_weight", -1.0, None)],
    # a gust period (the start time is drawn over one) must be finite: not 1e-300 Hz
    "particle_gym/ChainHold-v0": [("wind_frequency", 0.0, None), ("wind_frequency", 1e-300, None)],
}

BAD_KWARG_CASES = [(env_id, *case) for env_id in ENV_IDS
                   for case in _common_bad_kwargs() + TASK_BAD_KWARGS.get(env_id, [])]


def env_message(exc: BaseException) -> str:
    """The env's own message: gym.make re-raises a TypeError (our InvalidArgumentError is both)
    with "... was raised from the environment creator for <id> with kwargs (...)" appended, which
    would name every argument whatever the env said."""
    return str(exc).split(" was raised from the environment creator")[0]


@pytest.mark.parametrize(("env_id", "name", "value", "token"), BAD_KWARG_CASES,
                         ids=[f"{c[0].split('/')[1]}-{c[1]}={c[2]!r}" for c in BAD_KWARG_CASES])
def test_invalid_argument_raises_value_error_naming_it(env_id, name, value, token):
    with warnings.catch_warnings():
        # gym.make warns about an unknown render_mode before the env rejects it
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError) as excinfo:
            gym.make(env_id, **{name: value})
    message = env_message(excinfo.value)
    assert name in message
    assert (token or repr(value)) in message, message


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_unknown_argument_raises_value_error_naming_it(env_id):
    with pytest.raises(ValueError) as excinfo:
        gym.make(env_id, stiffness=100.0)
    assert "'stiffness'" in env_message(excinfo.value)


BOUNDARY_KWARGS = [
    {"n_particles": 2}, {"restitution": 0.0}, {"restitution": 1.0}, {"rest_speed": 0.0},
    {"spring_stiffness": 0.0},
    {"spring_damping": 0.0}, {"gravity": 0.0}, {"drag": 0.0}, {"max_force": 0.0},
    {"reset_noise_scale": 0.0}, {"substeps": 1}, {"integrator": "euler"},
    {"integrator": "semi_implicit_euler"}, {"integrator": "midpoint"}, {"integrator": "verlet"},
    {"actuated": "head"}, {"box_size": 2.0},
]


@pytest.mark.parametrize("kwargs", BOUNDARY_KWARGS, ids=lambda k: "-".join(map(str, k.items())))
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_valid_edge_arguments_are_accepted(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, reward, *_ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and math.isfinite(reward)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_get_state_returns_copies_and_set_state_round_trips(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    p = params(env)
    x, v = get_state(env)
    assert x.shape == v.shape == (p.n_particles, p.dim)
    assert x.dtype == v.dtype == np.float64
    x[:] = 0.0  # a copy: the env does not change
    assert not np.array_equal(get_state(env)[0], x)
    lower, upper = box_bounds(p)
    x_new, v_new = mid_air_state(p, height=1.0, seed=4)
    x_new[0] = lower  # a corner is inside the box (the walls included)
    env.unwrapped.set_state(x_new, v_new)
    assert_state_equal(get_state(env), (x_new, v_new))
    x_new[:] = 0.0  # set_state copies its input too
    assert not np.array_equal(get_state(env)[0], x_new)


def _bad_states(p):
    """name -> (x, v) that set_state must refuse, for a chain of params p."""
    n, d = p.n_particles, p.dim
    lower, upper = box_bounds(p)
    x, v = mid_air_state(p, height=1.0, seed=1)

    def changed(arr, index, value):
        out = arr.copy()
        out[index] = value
        return out

    return {
        "x_extra_particle": (np.vstack([x, x[:1]]), v),
        "x_extra_axis": (np.hstack([x, np.zeros((n, 1))]), v),
        "x_flat": (x.ravel(), v),
        "v_flat": (x, v.ravel()),
        "v_short": (x, v[:-1]),
        "x_nan": (changed(x, (1, 0), np.nan), v),
        "x_inf": (changed(x, (0, 1), np.inf), v),
        "v_nan": (x, changed(v, (2, 1), np.nan)),
        "v_inf": (x, changed(v, (0, 0), -np.inf)),
        "x_right_of_box": (changed(x, (0, 0), upper[0] + 1e-9), v),
        "x_left_of_box": (changed(x, (n - 1, 0), lower[0] - 0.5), v),
        "x_below_floor": (changed(x, (1, 1), -1e-6), v),
        "x_above_ceiling": (changed(x, (2, 1), upper[1] + 3.0), v),
        "x_not_numbers": ([["a"] * d] * n, v),
    }


BAD_STATE_NAMES = list(_bad_states(types.SimpleNamespace(
    n_particles=4, dim=2, rest_length=0.2, box_size=(2.0, 2.0))))


@pytest.mark.parametrize("bad", BAD_STATE_NAMES)
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_set_state_rejects_bad_states_and_changes_nothing(env_id, bad):
    env, twin = _twins(env_id)
    x, v = _bad_states(params(env))[bad]
    before = get_state(env)
    with pytest.raises(ValueError):
        env.unwrapped.set_state(x, v)
    assert_state_equal(get_state(env), before)
    _assert_twins_continue_alike(env, twin)


def _target_index(p):
    """Slice of the target in ChainReach's observation (its docstring's table): after the
    positions and velocities, 2 n d entries."""
    start = 2 * p.n_particles * p.dim
    return slice(start, start + p.dim)


def test_reach_reset_option_sets_the_target():
    env = gym.make(REACH)
    target = np.array([0.55, 1.25])
    obs, _ = env.reset(seed=0, options={"target": target})
    p = params(env)
    assert same_bits(obs[_target_index(p)], target)
    for _ in range(3):
        obs, reward, _, _, info = env.step(env.action_space.sample())
        x, _ = get_state(env)
        distance = np.linalg.norm(x[-1] - target)
        assert info["distance"] == pytest.approx(distance, rel=1e-14, abs=1e-15)
        assert info["reward_distance"] == pytest.approx(-distance, rel=1e-14, abs=1e-15)
        assert same_bits(obs[_target_index(p)], target)
    # a corner of the box is a valid target; the next reset without options draws a new one
    lower, _ = box_bounds(p)
    obs, _ = env.reset(options={"target": lower})
    assert same_bits(obs[_target_index(p)], lower)
    obs, _ = env.reset()
    assert not np.array_equal(obs[_target_index(p)], lower)


BAD_TARGETS = {
    "one_number": [0.5],
    "three_numbers": [0.5, 1.0, 0.3],
    "nan": [np.nan, 1.0],
    "inf": [0.0, np.inf],
    "right_of_box": [1.5, 1.0],
    "below_floor": [0.0, -0.2],
    "not_numbers": ["a", "b"],
    "nested": [[0.5, 1.0]],
}




@pytest.mark.parametrize("bad", list(BAD_TARGETS))
def test_reach_bad_target_raises_and_changes_nothing(bad):
    env, twin = _twins(REACH)
    before = get_state(env)
    with pytest.raises(ValueError, match="target"):
        env.reset(options={"target": BAD_TARGETS[bad]})
    assert_state_equal(get_state(env), before)
    _assert_twins_continue_alike(env, twin)
    # nor did the failed reset consume the random stream
    assert_same_step(env.reset(), twin.reset())


def test_reach_refused_seeded_reset_keeps_the_random_stream():
    env, twin = _twins(REACH)
    with pytest.raises(ValueError, match="target"):
        env.reset(seed=5, options={"target": [9.0, 9.0]})
    assert_same_step(env.reset(), twin.reset())


# --- info --------------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_step_info_has_energy_contacts_diverged_and_reward_terms(env_id):
    env = gym.make(env_id, max_episode_steps=40)
    p = params(env)
    env.reset(seed=11)
    rng = np.random.default_rng(3)
    contacts = 0
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(
            rng.uniform(-1, 1, env.action_space.shape))
        for key in ("energy", "n_contacts", "n_impacts", "n_resting", "n_fixes", "diverged"):
            assert key in info, key
        assert isinstance(info["n_contacts"], (int, np.integer)) and info["n_contacts"] >= 0
        assert isinstance(info["diverged"], (bool, np.bool_)) and not info["diverged"]
        x, v = get_state(env)
        assert info["energy"] == pytest.approx(chain_energy(x, v, p), rel=1e-12, abs=1e-12)
        terms = [value for key, value in info.items() if key.startswith("reward_")]
        assert len(terms) >= 2, info
        assert math.fsum(terms) == pytest.approx(reward, rel=1e-12, abs=1e-12)
        contacts += info["n_contacts"]
        if terminated or truncated:
            env.reset()
    # both tasks start low enough to hit the floor within 100 steps: the count is not idle
    assert contacts > 0


def test_reach_info_distance_success_and_termination():
    env = gym.make(REACH)
    p = params(env)
    rng = np.random.default_rng(0)
    for _ in range(20):
        target = rng.uniform(*box_bounds(p))
        env.reset(seed=int(rng.integers(1 << 30)), options={"target": target})
        _, _, terminated, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        x, _ = get_state(env)
        assert info["distance"] == pytest.approx(np.linalg.norm(x[-1] - target), rel=1e-14)
        assert info["is_success"] == (info["distance"] < p.success_radius)
        assert terminated == info["is_success"]
    # a target where the tail already is: success, and the episode ends, after one step
    env.reset(seed=1)
    x, _ = get_state(env)
    env.reset(seed=1, options={"target": x[-1]})
    _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
    assert info["distance"] < p.success_radius
    assert info["is_success"] and terminated and not truncated and not info["diverged"]


# --- divergence ---------------------------------------------------------------------------------

def _run_until_diverged(env, start=None, max_steps=100):
    """Zero-action steps from a reset (or from ``start`` = (x, v) set after it) until the
    episode ends. Returns (state before the last step, results); every result is checked finite,
    inside the box and inside the observation space on the way."""
    env.reset(seed=0)
    if start is not None:
        env.unwrapped.set_state(*start)
    zero = np.zeros(env.action_space.shape)
    lower, upper = box_bounds(params(env))
    n_pos = params(env).n_particles * params(env).dim
    results = []
    for _ in range(max_steps):
        before = get_state(env)
        obs, reward, terminated, truncated, info = env.step(zero)
        results.append((obs, reward, terminated, truncated, info))
        assert np.isfinite(obs).all() and math.isfinite(reward)
        assert math.isfinite(info["energy"])
        assert env.observation_space.contains(obs)
        positions = obs[:n_pos].reshape(-1, len(lower))
        assert np.all(positions >= lower) and np.all(positions <= upper)
        if terminated or truncated:
            return before, results
    pytest.fail(f"no episode end in {max_steps} steps")


def _assert_ends_diverged(env, before, results):
    *healthy, (obs, reward, terminated, truncated, info) = results
    assert terminated and not truncated and info["diverged"]
    assert not any(step[4]["diverged"] for step in healthy)
    # the diverged step hands back the (finite) state it started from
    assert_state_equal(get_state(env), before)
    n_pos = params(env).n_particles * params(env).dim
    assert same_bits(obs[:n_pos], before[0].ravel())
    assert same_bits(obs[n_pos:2 * n_pos], before[1].ravel())


def _euler_step(x, v, h, p):
    """One explicit Euler step of the chain without walls: x + h v, v + h a(x, v)."""
    return x + h * v, v + h * chain_accelerations(x, v, p)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_stiff_explicit_euler_terminates_diverged_with_finite_output(env_id):
    """Explicit Euler with one substep of h = ctrl_dt = 0.05 s on springs of k_s = 1e5 N/m
    (omega = sqrt(4 k_s/m) = 2000 rad/s) amplifies the spring modes by |1 + i h omega| ~ 100 in
    one step. From a chain in mid-air the env must refuse the very first step."""
    env = gym.make(env_id, spring_stiffness=1e5, substeps=1, integrator="euler")
    p = params(env)
    start = mid_air_state(p, height=1.0, seed=0)
    before, results = _run_until_diverged(env, start)
    assert len(results) == 1
    _assert_ends_diverged(env, before, results)
    # The refused step, recomputed independently: x moves by h v0 (< 3 cm), so no wall is
    # touched and the walls play no part; the numbers are finite, but with zero action nothing
    # can add energy (gravity and springs conserve it, drag and damping remove it), so the chain
    # can never move faster than sqrt(2 E0/m), all of E0 (>= 0: potential measured from the
    # floor) as the kinetic energy of one particle.
    x1, v1 = _euler_step(*start, p.ctrl_dt, p)
    lower, upper = box_bounds(p)
    assert np.all(x1 > lower + 0.1) and np.all(x1 < upper - 0.1)
    assert np.isfinite(x1).all() and np.isfinite(v1).all()
    e0 = chain_energy(*start, p)
    assert chain_energy(x1, v1, p) > 100.0 * e0
    assert np.linalg.norm(v1, axis=1).max() > 10.0 * math.sqrt(2.0 * e0 / p.particle_mass)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_blow_up_kept_finite_by_the_walls_terminates_diverged(env_id):
    """The default springs (omega = 63 rad/s) under explicit Euler with one substep: growth
    |1 + i h omega| = 3.3 per step, so a few healthy steps, then speeds far beyond the forces'
    reach while perfectly elastic walls keep every position inside the box and every number
    finite. The guard must still end the episode, never returning a runaway state."""
    env = gym.make(env_id, substeps=1, integrator="euler", restitution=1.0)
    before, results = _run_until_diverged(env)
    assert len(results) >= 2
    _assert_ends_diverged(env, before, results)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_non_finite_blow_up_terminates_diverged_with_finite_output(env_id):
    """A damper of k_d = 1e6 N s/m under explicit Euler multiplies the relative velocity of two
    neighbours by (1 - 2 h k_d/m) = -9999 per substep (h = 0.05/100 s): 100 substeps overflow a
    double (1e400 > 1.8e308) within one env step, so the raw state turns inf / nan."""
    env = gym.make(env_id, spring_damping=1e6, substeps=100, integrator="euler")
    p = params(env)
    start = mid_air_state(p, height=1.0, seed=0)
    before, results = _run_until_diverged(env, start)
    _assert_ends_diverged(env, before, results)
    x, v = before
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(p.substeps):
            x, v = _euler_step(x, v, p.ctrl_dt / p.substeps, p)
    assert not (np.isfinite(x).all() and np.isfinite(v).all())


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_default_settings_never_flag_divergence(env_id):
    env = gym.make(env_id)
    for *_, info in rollout(env, seed=2, n_steps=400)[1:]:
        assert not info.get("diverged", False)


def test_a_resting_chain_reaches_zero_velocity_not_subnormal_floats():
    # Drag shrinks a resting chain's sideways velocity by a constant factor every substep; left
    # alone it would pass through subnormal floats (slow arithmetic) on its way to zero.
    env = gym.make(REACH)
    env.reset(seed=0)
    batch = env.unwrapped.batch
    zero = np.zeros(env.action_space.shape)
    tiny = np.finfo(np.float64).tiny  # the smallest normal float64
    for _ in range(40_000):  # about 20,000 steps take |v| below 1e-200 m/s
        batch.advance(zero, single=True)
        v = np.abs(batch.system.v)
        assert not ((v > 0.0) & (v < tiny)).any()
    assert (batch.system.v == 0.0).all()  # at rest on the floor, exactly


# --- physics against independent references -----------------------------------------------------

def _reference_rollout(p, x0, v0, n_steps):
    """solve_ivp (DOP853, rtol = atol = 1e-12) of the zero-action chain ODE dy/dt = [v, a(x, v)],
    sampled at the end of each env step: (n_steps, 2 n d) rows of [x.ravel(), v.ravel()]."""
    n, d = x0.shape

    def rhs(_t, y):
        x = y[:n * d].reshape(n, d)
        v = y[n * d:].reshape(n, d)
        return np.concatenate([v.ravel(), chain_accelerations(x, v, p).ravel()])

    times = p.ctrl_dt * np.arange(1, n_steps + 1)
    sol = solve_ivp(rhs, (0.0, times[-1]), np.concatenate([x0.ravel(), v0.ravel()]),
                    method="DOP853", rtol=1e-12, atol=1e-12, t_eval=times)
    assert sol.success
    return sol.y.T


def _env_rollout(env_id, kwargs, x0, v0, n_steps):
    """(n_steps, 2 n d) rows [x.ravel(), v.ravel()] at every step's end of a zero-action rollout
    from (x0, v0); checks that no wall is touched."""
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    env.unwrapped.set_state(x0, v0)
    zero = np.zeros(env.action_space.shape)
    rows = []
    for _ in range(n_steps):
        *_, info = env.step(zero)
        assert info["n_contacts"] == 0 and not info["diverged"]
        x, v = get_state(env)
        rows.append(np.concatenate([x.ravel(), v.ravel()]))
    return np.array(rows)


def _max_error(rows, reference):
    return float(np.abs(rows - reference).max())


# Substep counts per integrator, in the asymptotic range at the default springs
# (omega_max = sqrt(4 k_s/m) = 63 rad/s, h omega = 3.2 / substeps): explicit Euler amplifies
# that mode and needs h omega << 1 before its error halves with h; implicit Euler damps it and
# is still pre-asymptotic at 20 substeps (measured slopes 0.80, 0.89 there; 0.95, 0.97 from 80).
ORDER_SUBSTEPS = {
    "euler": (80, 160, 320),
    "semi_implicit_euler": (20, 40, 80),
    "midpoint": (5, 10, 20, 40),
    "rk4": (5, 10, 20, 40, 80),
    "verlet": (20, 40, 80),
    "implicit_euler": (80, 160, 320),
}
ORDERS = {"euler": 1, "semi_implicit_euler": 1, "midpoint": 2, "rk4": 4, "verlet": 2,
          "implicit_euler": 1}


@pytest.mark.parametrize("integrator", list(ORDERS))
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("env_id", CHAIN_IDS)
def test_zero_action_rollout_converges_to_solve_ivp(env_id, dim, integrator):
    """A chain in mid-air (no wall is touched: n_contacts == 0 on every step) for 10 steps =
    0.5 s, against solve_ivp of the same ODE written independently above.

    The tolerance is the integrator's own error: a method of order p has a global error
    C h^p, so halving h must divide the measured error by 2^p; we accept 2^(p +- 0.3). A model
    mismatch of size delta (a wrong force law, sign or coefficient) would instead make the
    error level off at delta, and the ratios drop towards 1. The reference's own error (~1e-11)
    stays far below the finest error measured (rk4 at 80 substeps: ~2e-8).
    """
    box_size = (4.0,) * dim  # the chain falls 1.2 m from y = 3 in 0.5 s: 1.8 m above the floor
    probe = gym.make(env_id, dim=dim, box_size=box_size)
    p = params(probe)
    x0, v0 = mid_air_state(p, height=3.0, seed=dim)
    reference = _reference_rollout(p, x0, v0, n_steps=10)
    substeps = ORDER_SUBSTEPS[integrator]
    errors = np.array([_max_error(_env_rollout(env_id, dict(dim=dim, box_size=box_size,
                                                            integrator=integrator, substeps=s),
                                               x0, v0, len(reference)), reference)
                       for s in substeps])
    orders = np.log2(errors[:-1] / errors[1:])
    print(f"{env_id} dim={dim} {integrator} substeps {substeps}: errors {errors}, "
          f"orders {orders}")
    assert errors.min() > 1e-10, "round-off range: the orders would mean nothing"
    assert np.all(np.abs(orders - ORDERS[integrator]) <= 0.3), (errors, orders)


@pytest.mark.parametrize("env_id", CHAIN_IDS)
def test_default_integrator_error_matches_its_richardson_estimate(env_id):
    """At the registered default (rk4 at ctrl_dt / substeps), the error against solve_ivp at
    each step's end is bounded by what the integrator's own step halving predicts: for order
    p = 4, e(h) ~ 2^p/(2^p - 1) |y(h) - y(h/2)| = 16/15 |y(h) - y(h/2)|. In the asymptotic range
    (checked by the order test above: measured ratios 16 +- 3) that estimate is within 2 % of
    e(h); we allow 25 %, plus 1e-10 where an error component passes through zero."""
    box_size = (4.0, 4.0)
    p = params(gym.make(env_id, box_size=box_size))
    assert p.integrator == "rk4"
    x0, v0 = mid_air_state(p, height=3.0, seed=9)
    reference = _reference_rollout(p, x0, v0, n_steps=10)
    coarse = _env_rollout(env_id, dict(box_size=box_size), x0, v0, len(reference))
    fine = _env_rollout(env_id, dict(box_size=box_size, substeps=2 * p.substeps), x0, v0,
                        len(reference))
    error = np.abs(coarse - reference).max(axis=1)
    estimate = 16.0 / 15.0 * np.abs(coarse - fine).max(axis=1)
    print(f"{env_id}: rk4 error per step {error}, Richardson estimate {estimate}")
    assert np.all(error <= 1.25 * estimate + 1e-10), (error, estimate)
    assert 0.8 * estimate.max() <= error.max() <= 1.25 * estimate.max()


@pytest.mark.parametrize("env_id", CHAIN_IDS)
@pytest.mark.parametrize("dim", [2, 3])
def test_free_fall_with_drag_matches_closed_form(env_id, dim):
    """Zero stiffness and damping: the particles are independent, m dv/dt = m g - c v, so with
    lambda = c/m and v_inf = g/lambda (downwards, on y only), D = v0 - v_inf:
    v(t) = v_inf + D e^(-lambda t), x(t) = x0 + v_inf t + D (1 - e^(-lambda t))/lambda.

    Tolerance, from RK4 on this linear ODE with z = h lambda: per substep the velocity's error is
    |e^(-z) - (1 - z + z^2/2 - z^3/6 + z^4/24)| |D| <= z^5/120 |D| and the position's
    h z^4/120 |D| (its increment h (1 - z/2 + z^2/6 - z^3/24) D vs (1 - e^(-z)) D / lambda).
    The scheme contracts (|R(-z)| < 1), so after N substeps (time t) the velocity is within
    N z^5/120 max|D| and the position within t z^4/120 max|D| + t (velocity bound); we add
    1e-12 for round-off."""
    drag = 0.2  # lambda = 2 /s: e^(-1) over the 0.5 s, so drag is a first-order effect
    box_size = (4.0,) * dim
    env = gym.make(env_id, dim=dim, box_size=box_size, spring_stiffness=0.0, spring_damping=0.0,
                   drag=drag, integrator="rk4")
    p = params(env)
    env.reset(seed=0)
    x0, v0 = mid_air_state(p, height=3.0, seed=5)
    env.unwrapped.set_state(x0, v0)
    lam = p.drag / p.particle_mass
    v_inf = np.zeros(dim)
    v_inf[1] = -p.gravity / lam
    gravity = np.zeros(dim)
    gravity[1] = -p.gravity
    z = lam * p.ctrl_dt / p.substeps
    max_d = np.abs(v0 - v_inf).max()
    zero = np.zeros(env.action_space.shape)
    no_drag_gap = 0.0
    for k in range(1, 11):
        *_, info = env.step(zero)
        assert info["n_contacts"] == 0
        t = k * p.ctrl_dt
        decay = math.exp(-lam * t)
        v_exact = v_inf + (v0 - v_inf) * decay
        x_exact = x0 + v_inf * t + (v0 - v_inf) * (1.0 - decay) / lam
        tol_v = k * p.substeps * z ** 5 / 120.0 * max_d + 1e-12
        tol_x = t * z ** 4 / 120.0 * max_d + t * tol_v + 1e-12
        x, v = get_state(env)
        np.testing.assert_allclose(v, v_exact, rtol=0, atol=tol_v)
        np.testing.assert_allclose(x, x_exact, rtol=0, atol=tol_x)
        no_drag_gap = max(no_drag_gap, np.abs(x - (x0 + v0 * t + 0.5 * gravity * t ** 2)).max())
    assert tol_x < 1e-7 < 0.05 < no_drag_gap  # the bound is tight enough to test the drag term


@pytest.mark.parametrize("actuated", ["all", "head"])
@pytest.mark.parametrize("env_id", CHAIN_IDS)
def test_action_is_a_constant_force_of_max_force_times_action(env_id, actuated):
    """No gravity, drag or springs: each actuated particle moves as x0 + v0 t + F t^2/(2 m) with
    F = max_force * action (entry i * dim + k: particle i, axis k), the others as x0 + v0 t.
    RK4 integrates this quadratic exactly (to round-off)."""
    env = gym.make(env_id, actuated=actuated, gravity=0.0, drag=0.0, spring_stiffness=0.0,
                   spring_damping=0.0, box_size=(4.0, 4.0), max_force=0.7, integrator="rk4")
    p = params(env)
    env.reset(seed=0)
    x0, v0 = mid_air_state(p, height=2.0, seed=3)
    v0 *= 0.2
    env.unwrapped.set_state(x0, v0)
    n_act = p.n_particles if actuated == "all" else 1
    assert env.action_space.shape == (n_act * p.dim,)
    action = np.linspace(-0.9, 0.8, n_act * p.dim)
    force = np.zeros_like(x0)
    force[:n_act] = p.max_force * action.reshape(n_act, p.dim)
    for k in range(1, 4):
        *_, info = env.step(action)
        assert info["n_contacts"] == 0
        t = k * p.ctrl_dt
        x, v = get_state(env)
        np.testing.assert_allclose(x, x0 + v0 * t + 0.5 * force / p.particle_mass * t ** 2,
                                   rtol=0, atol=1e-13)
        np.testing.assert_allclose(v, v0 + force / p.particle_mass * t, rtol=0, atol=1e-13)


# --- soak --------------------------------------------------------------------------------------

# Extreme settings: stiff springs (omega = sqrt(4 k_s/m) = 632 rad/s), perfectly elastic walls,
# forces of 50 N on 0.1 kg (50 g), few substeps. rk4 at 15 substeps runs at h omega = 2.1 < 2.83
# (stable, violent but legitimate motion: nothing may be flagged diverged); semi-implicit Euler at
# 16 substeps sits at h omega = 1.98, on its stability limit 2 (episodes blow up now and then).
SOAK = {
    "rk4_stable": dict(integrator="rk4", substeps=15),
    "symplectic_euler_at_limit": dict(integrator="semi_implicit_euler", substeps=16),
}


@pytest.mark.parametrize("setting", list(SOAK))
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_soak_random_actions_on_extreme_settings(env_id, setting):
    env = gym.make(env_id, spring_stiffness=1e4, restitution=1.0, max_force=50.0, **SOAK[setting])
    space = env.observation_space
    rng = np.random.default_rng(2024)
    obs, _ = env.reset(seed=2024)
    assert space.contains(obs)
    n_steps, n_diverged, n_episodes, n_contact_steps = 10_000, 0, 0, 0
    bad = []
    for step in range(n_steps):
        # wider than [-1, 1]: the clipping path is soaked as well
        obs, reward, terminated, truncated, info = env.step(
            rng.uniform(-1.5, 1.5, env.action_space.shape))
        if not (np.isfinite(obs).all() and math.isfinite(reward) and space.contains(obs)
                and math.isfinite(info["energy"])):
            bad.append(step)
        n_diverged += bool(info["diverged"])
        n_contact_steps += info["n_contacts"] > 0
        if terminated or truncated:
            n_episodes += 1
            obs, _ = env.reset()
            if not space.contains(obs):
                bad.append(step)
    print(f"{env_id} {setting}: {n_steps} steps, {n_episodes} episodes, {n_diverged} diverged, "
          f"{n_contact_steps} steps with wall contacts")
    assert bad == []
    assert n_contact_steps > n_steps // 10  # the walls are really being hit
    if setting == "rk4_stable":
        assert n_diverged == 0
    else:
        assert 0 < n_diverged < n_steps // 2  # both the guard and healthy steps are exercised


# --- pickling and subprocess vector envs ---------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_pickled_env_steps_identically(env_id):
    env = gym.make(env_id, max_episode_steps=20)
    env.reset(seed=4)
    for _ in range(3):
        env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    assert_state_equal(get_state(clone), get_state(env))
    rng = np.random.default_rng(8)
    # through the time limit and an unseeded reset (the random stream travels with the pickle)
    for _ in range(30):
        a = rng.uniform(-1, 1, env.action_space.shape)
        step, step_clone = env.step(a), clone.step(a)
        assert_same_step(step, step_clone)
        if step[2] or step[3]:
            assert_same_step(env.reset(), clone.reset())


def _async_matches_singles(env_fns, env_id, context):
    """AsyncVectorEnv over ``env_fns`` (2 workers) vs two gym.make envs seeded 10 and 11."""
    envs = gym.vector.AsyncVectorEnv(env_fns, context=context)
    try:
        singles = [gym.make(env_id) for _ in range(2)]
        obs, _ = envs.reset(seed=10)
        for i, single in enumerate(singles):
            assert same_bits(obs[i], single.reset(seed=10 + i)[0])
        rng = np.random.default_rng(0)
        for _ in range(5):
            actions = rng.uniform(-1, 1, envs.action_space.shape)
            obs, rewards, *_ = envs.step(actions)
            for i, single in enumerate(singles):
                single_obs, single_reward, *_ = single.step(actions[i])
                assert same_bits(obs[i], single_obs)
                assert same_bits(rewards[i], single_reward)
    finally:
        envs.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_async_vector_env_with_two_workers(env_id):
    _async_matches_singles([functools.partial(gym.make, env_id)] * 2, env_id, context=None)


def test_async_vector_env_workers_from_pickled_envs():
    """Each worker (a separate process) receives the env pickled and steps it."""
    blob = pickle.dumps(gym.make(REACH))
    _async_matches_singles([functools.partial(pickle.loads, blob)] * 2, REACH, context=None)


# --- metadata ----------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_render_fps_is_one_over_ctrl_dt(env_id):
    envs = {ctrl_dt: gym.make(env_id, ctrl_dt=ctrl_dt) for ctrl_dt in (0.05, 0.02, 0.03)}
    envs[None] = gym.make(env_id)
    for ctrl_dt, env in envs.items():
        expected = 1.0 / params(env).ctrl_dt
        if ctrl_dt is not None:
            assert params(env).ctrl_dt == ctrl_dt
        assert env.metadata["render_fps"] == pytest.approx(expected, rel=1e-12)
        assert env.unwrapped.metadata["render_fps"] == pytest.approx(expected, rel=1e-12)
