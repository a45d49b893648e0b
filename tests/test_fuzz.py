"""Property test over every constructor argument and every public call of the single envs.

For each id, hypothesis draws a few arguments (each a value inside its declared range, one beyond
it, or one of the wrong type), builds the env, then makes a few public calls (``reset`` with a
seed and options, ``step``, ``set_state``) with good or bad arguments, and finally steps 200
random actions. The properties:

* a refusal is a ``ValueError`` or ``TypeError`` whose message names the parameter, and a refused
  call leaves the state (positions, velocities, time, random stream) unchanged;
* an accepted env stores every argument converted (a float, an int, a str, a tuple of floats);
* every accepted step has a finite reward and finite infos, an observation inside
  ``observation_space`` and no particle behind a wall (``test_faults.WALL_TOLERANCE``).

The example count is bounded and the run derandomized (the same examples on every run). With the
compiled kernels in numba's cache the three ids take a few seconds; the first run on a machine
compiles the kernels of each integrator and dimension it draws (about 20 s each).
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from test_faults import (
    IDS,
    WALL_TOLERANCE,
    arg_fields,
    assert_same_state,
    fit_bounce,
    make,
    outside_walls,
    state,
)

FUZZ = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# how a refusal states a range: an interval "[0, 1]", "(0, 1000]", or a list of choices
RANGE = re.compile(r"[\[(][^\])]*,[^\])]*[\])]|one of")

# wrong-typed values: never a number, some never anything an argument accepts
WRONG_TYPES = st.one_of(
    st.none(), st.booleans(), st.sampled_from(["1.0", "2", "", "auto", "all", "rk4", "nan"]),
    st.complex_numbers(max_magnitude=10.0, allow_nan=False), st.just(float("nan")),
    st.just(math.inf), st.just(-math.inf), st.lists(st.floats(0.0, 1.0), max_size=3),
    st.just(np.array([0.5, 0.5])), st.just(object()))


def _numeric(values):
    """``values`` as given, as numpy scalars, or (for floats) as float32 (which may round just
    beyond a bound: then a refusal is the right answer)."""
    return st.one_of(values, values.map(np.float64), values.map(np.float32))


def good_and_bad(meta, default):
    """(in-range values, out-of-range or wrong-typed values) of one argument."""
    if meta.bounds is not None:
        low, high, low_open, high_open = meta.bounds
        if isinstance(default, int) and not isinstance(default, bool):
            good = st.one_of(st.integers(low, high), st.integers(low, high).map(np.int64),
                             st.integers(low, high).map(np.uint16))
            beyond = st.one_of(st.integers(max_value=low - 1), st.integers(min_value=high + 1),
                               st.integers(low, high).map(float))
            return good, st.one_of(beyond, WRONG_TYPES)
        edges = [v for v, is_open in ((low, low_open), (high, high_open)) if not is_open]
        if low == 0.0 and not low_open:
            edges.append(-0.0)  # equal to 0.0, and numpy's uniform refuses it as a half-width
        inside = st.floats(low, high, exclude_min=low_open, exclude_max=high_open)
        good = _numeric(st.one_of(inside, st.sampled_from(edges)) if edges else inside)
        beyond = []
        if math.isfinite(low):
            beyond.append(st.floats(max_value=low, exclude_max=not low_open, allow_nan=False))
        if math.isfinite(high):
            beyond.append(st.floats(min_value=high, exclude_min=not high_open, allow_nan=False))
        return good, st.one_of(*beyond, WRONG_TYPES)
    return None


def strategies(env_id):
    """{name: (good, bad)} for every argument of ``env_id`` (and render_mode)."""
    out = {f.name: good_and_bad(f.metadata["arg"], f.default) for f in arg_fields(env_id)}
    lengths = st.floats(1e-6, 1000.0)
    out["box_size"] = (st.one_of(lengths, st.tuples(lengths, lengths), lengths.map(np.float32)),
                       st.one_of(st.floats(max_value=0.0), st.floats(min_value=1000.0,
                                                                   exclude_min=True),
                                 st.tuples(lengths, lengths, lengths, lengths), WRONG_TYPES))
    out["substeps"] = (st.one_of(st.integers(1, 20), st.just("auto")),
                       st.one_of(st.integers(max_value=0), st.integers(min_value=100_001),
                                 st.just("AUTO"), st.just(3.0), WRONG_TYPES))
    out["integrator"] = (st.sampled_from(["euler", "semi_implicit_euler", "midpoint", "rk4",
                                          "verlet", "implicit_euler"]),
                         st.one_of(st.just("RK4"), st.just(["rk4"]), WRONG_TYPES))
    out["actuated"] = (st.sampled_from(["all", "head"]),
                       st.one_of(st.just("tail"), st.just(0), WRONG_TYPES))
    out["parallel"] = (st.sampled_from(["auto", True, False]),
                       st.one_of(st.just("yes"), st.just(1), st.just(None)))
    out["render_mode"] = (st.just(None), st.one_of(st.just("png"), st.just(3), st.just("RGB")))
    missing = [name for name, pair in out.items() if pair is None]
    assert not missing, f"no strategy for {missing}"
    return out


STRATEGIES = {env_id: strategies(env_id) for env_id in IDS}
# the arguments checked by their bounds: every "bad" value drawn for them is invalid
BOUNDED = {env_id: {f.name for f in arg_fields(env_id) if f.metadata["arg"].bounds is not None}
           for env_id in IDS}


def refused(excinfo_value, *names) -> None:
    """A refusal is a ValueError or TypeError whose message names one of ``names``."""
    assert isinstance(excinfo_value, (ValueError, TypeError)), repr(excinfo_value)
    message = str(excinfo_value)
    assert any(name in message for name in names), f"{names} not named in: {message}"


def check_stored_converted(env) -> None:
    for part in (env.unwrapped.batch.scene_params, env.unwrapped.batch.env_params,
                 env.unwrapped.batch.task_params):
        for f in dataclasses.fields(part):
            value = getattr(part, f.name)
            if isinstance(value, tuple):
                assert all(type(v) is float for v in value), (f.name, value)
            else:
                assert type(value) in (float, int, str, bool), (f.name, type(value))


def check_step(env, result, where: str) -> None:
    obs, reward, terminated, truncated, info = result
    assert np.isfinite(reward), f"{where}: reward {reward}"
    assert all(np.isfinite(v) for v in info.values()), f"{where}: info {info}"
    assert env.observation_space.contains(obs), f"{where}: observation outside the space"
    assert outside_walls(env) <= WALL_TOLERANCE, f"{where}: a particle outside the walls"


def public_calls(env, data) -> None:
    """A few public calls with good or bad arguments; refusals must name the argument and change
    nothing."""
    unwrapped = env.unwrapped
    shape = env.action_space.shape
    x_shape = unwrapped.batch.system.x.shape[1:]
    lower, upper = unwrapped.batch.scene.lower, unwrapped.batch.scene.upper
    for i in range(data.draw(st.integers(0, 4), label="calls")):
        call = data.draw(st.sampled_from(["reset", "step", "set_state"]), label=f"call {i}")
        before = state(env)
        if call == "reset":
            seed = data.draw(st.one_of(st.none(), st.integers(0, 2 ** 32),
                                       st.integers(max_value=-1), st.floats(0, 10),
                                       st.just("1"), st.just(np.int64(5))), label="seed")
            options = data.draw(st.one_of(
                st.none(), st.just({}), st.just({"target": [0.0, 1.0]}),
                st.just({"target": "far"}), st.just({"trget": 1}), st.just(["target"]),
                st.just("target")), label="options")
            try:
                env.reset(seed=seed, options=options)
            except Exception as exc:  # noqa: BLE001 -- the property is about what is raised
                refused(exc, "seed", "options")
                assert_same_state(before, state(env))
            continue
        if call == "step":
            action = data.draw(st.one_of(
                st.lists(st.floats(-10, 10), min_size=shape[0], max_size=shape[0]),
                st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=shape[0],
                         max_size=shape[0]),
                st.lists(st.floats(-1, 1), max_size=shape[0] + 2),
                st.just(np.zeros(shape, complex)), st.just(None), st.just("0")), label="action")
            try:
                result = env.step(action)
            except Exception as exc:  # noqa: BLE001
                refused(exc, "action")
                assert_same_state(before, state(env))
            else:
                check_step(env, result, "fuzzed step")
                if result[2] or result[3]:
                    env.reset()
            continue
        inside = st.lists(st.floats(0.0, 1.0), min_size=x_shape[0] * x_shape[1],
                          max_size=x_shape[0] * x_shape[1]).map(
            lambda u: lower + (upper - lower) * np.reshape(u, x_shape))
        x = data.draw(st.one_of(inside, st.just(np.full(x_shape, 1e9)), st.just(np.zeros(3)),
                                st.just("x")), label="x")
        limit = unwrapped.batch.speed_limit
        v = data.draw(st.one_of(st.just(np.zeros(x_shape)),
                                st.just(np.full(x_shape, 0.5 * limit / x_shape[1])),
                                st.just(np.full(x_shape, 2.0 * limit)),
                                st.just(np.full(x_shape, np.nan)), st.just([None])), label="v")
        try:
            unwrapped.set_state(x, v)
        except Exception as exc:  # noqa: BLE001
            refused(exc, "x", "v")
            assert_same_state(before, state(env))
        else:
            check_step(env, env.step(np.zeros(shape)), "step after set_state")
            env.reset()


def fuzz(env_id, data) -> None:
    table = STRATEGIES[env_id]
    names = data.draw(st.lists(st.sampled_from(sorted(table)), unique=True, max_size=5),
                      label="arguments")
    bad = data.draw(st.sampled_from(names), label="bad") if names and data.draw(
        st.booleans(), label="one bad") else None
    kwargs = {name: data.draw(table[name][1] if name == bad else table[name][0], label=name)
              for name in names}
    if bad != "box_size":
        kwargs = fit_bounce(env_id, kwargs)  # a target and a start that fit a low box
    try:
        env = make(env_id, **kwargs)
    except Exception as exc:  # noqa: BLE001
        refused(exc, *kwargs)
        if bad is not None and str(exc).startswith(bad):
            # the refusal of the bad value itself states it and the valid range
            assert repr(kwargs[bad]) in str(exc) or str(kwargs[bad]) in str(exc), str(exc)
            assert RANGE.search(str(exc)), f"no range in: {exc}"
            event("refused: the bad value, stated")
        event("refused")
        return
    event("accepted")
    # a value beyond a declared range or of the wrong type is never accepted
    assert bad is None or bad not in BOUNDED[env_id], f"{bad}={kwargs[bad]!r} was accepted"
    check_stored_converted(env)
    env.reset(seed=data.draw(st.integers(0, 1000), label="seed"))
    public_calls(env, data)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for i in range(200):
        result = env.step(rng.uniform(-1.0, 1.0, env.action_space.shape))
        check_step(env, result, f"step {i} of {kwargs}")
        if result[2] or result[3]:
            env.reset()


@pytest.mark.parametrize("env_id", IDS)
@FUZZ
@given(data=st.data())
def test_fuzz(env_id, data):
    fuzz(env_id, data)
