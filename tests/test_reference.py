"""The DOP853 reference (particle_gym/bench/reference.py) follows the contact model: bounces,
slow arrivals into contact, sliding contact and lift-off, against closed forms.

Tolerances. The solve runs at rtol = atol = 1e-12 per step. On these smooth, short problems
(<= 5 s, a few hundred steps) its global position error stays near 1e-12 m; the bound used is
1e-10 m (m/s), so a test fails on a wrong model (a missed impact, a contact that sinks or holds
too long: errors of 1e-3 m and more) and not on the solver's own error. Event times are polished
by Newton to their root, so the bound on them is 1e-9 s; the lift-off test allows for the
lift-off threshold LIFT_ACCEL = 1e-9 m/s^2, which delays a lift-off by LIFT_ACCEL / (d a_n/dt)
(2e-11 s there). A particle in contact with the floor (normal (0, 1)) keeps y = 0 exactly: the
removal of the normal component is exact in floating point for an axis normal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from particle_gym.bench import accuracy
from particle_gym.bench import reference as ref
from particle_gym.bench.scenes import Scene, bounce, drag_floor, env_default
from particle_gym.physics import ModelBuilder

G = 9.81
POS = 1e-10  # m (and m/s): see the module docstring
TIME = 1e-9  # s
# m/s: the rest speed the scenes below were laid out for (slow arrivals at a few cm/s, bounces
# above); the walls' default, 1 m/s, is checked in test_the_closed_form_bounce_count
REST = 0.1


def scene(model, x0, v0, controls, ctrl_dt=0.05):
    return accuracy._check_scene(model, x0, v0, controls, ctrl_dt)


def ball_model(walls, restitution=0.8, mass=0.1):
    """One particle under gravity; ``walls``: [(point, normal)]."""
    b = ModelBuilder(dim=2)
    b.set_rest_speed(REST)
    b.add_particle([0.0, 0.0], mass)
    b.add_gravity([0.0, -G])
    for point, normal in walls:
        b.add_wall(point, normal, restitution=restitution)
    return b.finalize()


FLOOR = ([0.0, 0.0], [0.0, 1.0])
RIGHT = ([1.0, 0.0], [-1.0, 0.0])


# --- the closed-form checks of the report ---------------------------------------------------

@pytest.mark.parametrize("drag", [0.0, 0.05])
def test_a_block_slides_on_the_floor_under_a_push(drag):
    r = accuracy.sliding_check(drag)
    assert r["position_error"] < POS
    assert r["height"] == 0.0
    assert r["in_contact"]  # from t = 0 to the end
    assert r["events"] == 0


@pytest.mark.parametrize("kr, rest_speed", [(0.8, ref.REST_SPEED), (0.5, ref.REST_SPEED),
                                            (0.8, 0.1), (0.5, 0.1)])
def test_a_dropped_ball_bounces_the_closed_form_number_of_times_then_rests(kr, rest_speed):
    r = accuracy.drop_check(kr, 1.0, rest_speed)
    assert r["bounces"] == r["expected_bounces"] > 0
    assert r["rests"] == 1 and r["lifts"] == 0
    assert r["apex_error"] < 1e-9  # relative; the last apex is ~5e-4 m, abs error ~1e-12 m
    assert r["time_error"] < TIME
    assert r["rest_offset"] == 0.0  # y = 0, v = 0 after the arrival


def test_the_closed_form_bounce_count():
    # u_n = 0.8^n sqrt(2 g) > 1 m/s (the default rest speed) for n = 0..6, u_7 = 0.93 m/s;
    # > 0.1 m/s for n = 0..16, u_17 = 0.0997 m/s
    assert ref.REST_SPEED == 1.0
    assert accuracy.drop_check()["expected_bounces"] == 7
    assert accuracy.drop_check(rest_speed=0.1)["expected_bounces"] == 17


@pytest.mark.parametrize("theta", [30.0, 60.0])
def test_a_particle_slides_down_a_frictionless_incline(theta):
    r = accuracy.incline_check(theta)
    assert r["position_error"] < POS and r["velocity_error"] < POS
    assert r["depth"] < 1e-14
    assert r["in_contact"] and r["events"] == 0


def test_a_growing_wind_lifts_a_resting_particle_at_the_closed_form_time():
    r = accuracy.liftoff_check()
    assert r["lifts"] == 1
    assert r["lift_time_error"] < TIME
    assert r["position_error"] < POS
    assert r["resting_height"] == 0.0


def test_the_lift_off_time_error_is_the_threshold_delay():
    # t_L solves A sin(omega t) / m - g = LIFT_ACCEL, not = 0: the delay of the threshold
    m, amplitude, omega = 0.1, 2.0, math.pi
    t_zero = math.asin(m * G / amplitude) / omega
    t_threshold = math.asin(m * (G + ref.LIFT_ACCEL) / amplitude) / omega
    delay = t_threshold - t_zero
    assert 1e-12 < delay < 1e-10
    assert accuracy.liftoff_check()["lift_time_error"] == pytest.approx(delay, rel=1e-3)


# --- more contact rules ------------------------------------------------------------------------

def test_a_control_step_above_the_weight_lifts_at_the_action_boundary():
    m = 0.1
    model = ball_model([FLOOR], mass=m)
    controls = np.zeros((10, 1, 2))
    controls[:4, 0, 1] = 0.5 * m * G  # pressed less, still pressed
    controls[4:, 0, 1] = 1.5 * m * G  # net a = g / 2 upwards from t = 0.2 s
    r = ref.solve(scene(model, [0.0, 0.0], [0.0, 0.0], controls))
    assert [(e.kind, e.t) for e in r.events] == [("rest", 0.0), ("lift", pytest.approx(0.2))]
    assert all(c == {(0, 0)} for c in r.contacts[:4]) and r.contacts[4] == frozenset()
    t = 0.05 * np.arange(11)
    exact = np.where(t > 0.2, 0.25 * G * (t - 0.2) ** 2, 0.0)
    assert np.abs(r.x[:, 0, 1] - exact).max() < POS
    assert np.all(r.x[:5, 0, 1] == 0.0)


def test_after_a_lift_off_the_next_arrival_is_an_impact_again():
    # pushed up by 2 m g for one action, then free: it falls back onto the floor fast
    m = 0.1
    model = ball_model([FLOOR], mass=m)
    controls = np.zeros((12, 1, 2))
    controls[0, 0, 1] = 2.0 * m * G
    r = ref.solve(scene(model, [0.0, 0.0], [0.0, 0.0], controls))
    kinds = [e.kind for e in r.events]
    assert kinds[:3] == ["rest", "lift", "bounce"]  # starts on the floor, leaves at t = 0
    y1, v1 = 0.5 * G * 0.05 ** 2, G * 0.05  # at the end of the push
    speed = math.sqrt(v1 ** 2 + 2.0 * G * y1)
    t_impact = 0.05 + (v1 + speed) / G
    impact = r.events[2]
    assert impact.t == pytest.approx(t_impact, abs=TIME)
    assert impact.normal_velocity_before == pytest.approx(-speed, abs=POS)
    assert impact.normal_velocity_after == pytest.approx(0.8 * speed, abs=POS)


def test_an_impact_at_t0_bounces_and_a_slow_one_starts_in_contact():
    model = ball_model([FLOOR])
    controls = np.zeros((2, 1, 2))
    fast = ref.solve(scene(model, [0.0, 0.0], [0.0, -1.0], controls))
    assert fast.events[0].kind == "bounce" and fast.events[0].t == 0.0
    assert fast.v[1, 0, 1] == pytest.approx(0.8 - G * 0.05, abs=POS)
    for vy in (-0.05, 0.0, 0.05):  # |v_n| <= rest_speed on the plane: in contact, v_n <- 0
        slow = ref.solve(scene(model, [0.0, 0.0], [0.3, vy], controls))
        assert [e.kind for e in slow.events] == ["rest"]
        assert np.all(slow.x[1:, 0, 1] == 0.0) and np.all(slow.v[1:, 0, 1] == 0.0)
        assert slow.x[-1, 0, 0] == pytest.approx(0.3 * 0.1, abs=POS)  # slides on at 0.3 m/s


def test_a_sliding_particle_bounces_off_a_side_wall_and_keeps_sliding():
    model = ball_model([FLOOR, RIGHT])
    r = ref.solve(scene(model, [0.5, 0.0], [2.0, 0.0], np.zeros((10, 1, 2))))
    assert [(e.kind, e.wall) for e in r.events] == [("rest", 0), ("bounce", 1)]
    assert r.events[1].t == pytest.approx(0.25, abs=TIME)
    t = 0.05 * np.arange(11)
    exact = np.where(t <= 0.25, 0.5 + 2.0 * t, 1.0 - 1.6 * (t - 0.25))
    assert np.abs(r.x[:, 0, 0] - exact).max() < POS
    assert np.all(r.x[:, 0, 1] == 0.0)
    assert all(c == {(0, 0)} for c in r.contacts)


def test_a_slow_arrival_at_a_side_wall_rests_in_the_corner():
    model = ball_model([FLOOR, RIGHT])
    r = ref.solve(scene(model, [0.99, 0.0], [0.05, 0.0], np.zeros((10, 1, 2))))
    assert [(e.kind, e.wall) for e in r.events] == [("rest", 0), ("rest", 1)]
    assert r.events[1].t == pytest.approx(0.2, abs=TIME)
    # a_n = 0 on the side wall: the contact holds (no lift-off flicker)
    assert r.contacts[-1] == {(0, 0), (0, 1)}
    assert np.all(r.x[5:, 0] == [1.0, 0.0]) and np.all(r.v[5:, 0] == 0.0)


def test_zero_restitution_ends_an_impact_in_contact():
    model = ball_model([FLOOR], restitution=0.0)
    r = ref.solve(scene(model, [0.0, 0.2], [0.5, 0.0], np.zeros((10, 1, 2))))
    assert [e.kind for e in r.events] == ["bounce"]
    assert r.events[0].normal_velocity_after == 0.0
    assert r.contacts[-1] == {(0, 0)}
    assert np.all(r.x[-3:, 0, 1] == 0.0) and r.v[-1, 0, 0] == pytest.approx(0.5, abs=POS)


def test_a_flat_chain_dropped_on_the_floor_bounces_as_one_then_lies_there():
    # no drag, springs horizontal: every particle falls as a lone ball, all at the same time
    b = ModelBuilder(dim=2)
    b.set_rest_speed(REST)
    for i in range(4):
        b.add_particle([0.2 * i, 1.0], 0.1)
    for i in range(3):
        b.add_spring(i, i + 1, stiffness=100.0, damping=0.5, rest_length=0.2)
    b.add_gravity([0.0, -G])
    b.add_wall(*FLOOR, restitution=0.8)
    model = b.finalize()
    r = ref.solve(scene(model, model.initial_position, np.zeros((4, 2)),
                        np.zeros((100, 4, 2))))
    assert r.impacts == 4 * accuracy.drop_check(rest_speed=REST)["expected_bounces"]
    assert r.resting_arrivals == 4 and r.liftoffs == 0
    times = np.array([e.t for e in r.events]).reshape(-1, 4)
    assert np.all(times == times[:, :1])  # handled together
    assert r.contacts[-1] == {(i, 0) for i in range(4)}
    assert np.all(r.x[-1, :, 1] == 0.0) and np.all(r.v[-1, :, 1] == 0.0)
    assert np.abs(r.v[-1, :, 0]).max() < 1e-13  # the springs' round-off along the floor


def test_the_drag_floor_scene_slides_in_contact_and_its_centre_of_mass_is_exact():
    s = drag_floor()
    r = ref.solve(s)
    n = s.x0.shape[0]
    floor = frozenset((i, 2) for i in range(n))  # the box's wall 2 is the floor
    assert all(c == floor for c in r.contacts)
    assert [e.kind for e in r.events] == ["rest"] * n and all(e.t == 0.0 for e in r.events)
    assert np.all(r.x[:, :, 1] == 0.0)
    assert np.abs(r.x[:, :, 0]).max() < 0.9  # clear of the side walls at x = +-1 m
    # springs are internal: M X'' = F_x - k sum v_i, so X'' = F_x / M - (k / m) X'
    m, k = s.model.particle_mass[0], s.model.drag_coefficient[0]
    fx, mass, c = s.controls[0, -1, 0], n * m, k / m
    t = s.ctrl_dt * np.arange(s.num_actions + 1)
    exact = s.x0[:, 0].mean() + fx / (mass * c) * (t - (1.0 - np.exp(-c * t)) / c)
    assert np.abs(r.x[:, :, 0].mean(axis=1) - exact).max() < POS
    finer = ref.solve(s, 1e-13)
    assert np.abs(r.x - finer.x).max() < POS


def test_the_wall_scenes_events():
    # at the walls' 1 m/s rest speed: env_default has 4 bounces; in bounce, one of its 10
    # arrivals is slow (it stops, then the chain pulls it off again)
    r = ref.solve(env_default())
    assert (r.impacts, r.resting_arrivals, r.liftoffs) == (4, 0, 0)
    assert all(c == frozenset() for c in r.contacts)
    r = ref.solve(bounce())
    assert (r.impacts, r.resting_arrivals, r.liftoffs) == (9, 1, 1)
    # at 0.1 m/s all 10 are bounces
    r = ref.solve(bounce(), rest_speed=REST)
    assert (r.impacts, r.resting_arrivals, r.liftoffs) == (10, 0, 0)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_env_chain_thrashing_on_the_floor_keeps_the_contact_rules(seed):
    # the envs' chain started on the floor under random actions of up to 1.5 N per particle
    # (above m g = 0.98 N): bounces, slow arrivals and lift-offs all happen
    s = env_default(duration=1.0, seed=seed)
    s.x0[:, 1] = 0.0
    r = ref.solve(s, rest_speed=REST)
    assert r.impacts > 10 and r.resting_arrivals > 4 and r.liftoffs > 0
    normal = s.model.wall_normal
    offset = (s.model.wall_point * normal).sum(axis=1)
    for x, v, contacts in zip(r.x[1:], r.v[1:], r.contacts[1:], strict=True):
        depth = x @ normal.T - offset
        assert depth.min() >= -ref.TOUCH  # never behind a wall
        for i, w in contacts:
            assert abs(depth[i, w]) < 1e-15 and abs(v[i] @ normal[w]) < 1e-15
    # the same events in the same order at a 10x tighter tolerance, and the same trajectory
    # (measured: 1e-12 m, event times within 1e-11 s)
    finer = ref.solve(s, 1e-13, rest_speed=REST)
    assert ([(e.kind, e.particle, e.wall) for e in r.events]
            == [(e.kind, e.particle, e.wall) for e in finer.events])
    assert max(abs(e.t - f.t) for e, f in zip(r.events, finer.events, strict=True)) < TIME
    assert np.abs(r.x - finer.x).max() < POS


# --- refusals and bad input --------------------------------------------------------------------

def test_a_corner_of_non_orthogonal_walls_is_refused():
    s30 = math.sin(math.radians(30.0))
    model = ball_model([FLOOR, ([0.0, 0.0], [-s30, math.cos(math.radians(30.0))])])
    with pytest.raises(ref.ReferenceUnavailable, match="not orthogonal"):
        ref.solve(scene(model, [0.0, 0.0], [0.0, 0.0], np.zeros((2, 1, 2))))


def test_an_event_cascade_hits_the_cap(monkeypatch):
    model = ball_model([FLOOR])
    one_long_action = scene(model, [0.0, 1.0], [0.0, 0.0], np.zeros((1, 1, 2)), ctrl_dt=5.0)
    assert ref.solve(one_long_action).impacts == 17
    monkeypatch.setattr(ref, "MAX_EVENTS_PER_ACTION", 5)
    with pytest.raises(ref.ReferenceUnavailable, match="more than 5 contact events"):
        ref.solve(one_long_action)


@pytest.mark.parametrize("kwargs, match", [
    ({"rtol": 0.0}, "rtol must be a number in"),
    ({"rtol": float("nan")}, "rtol must be a number in"),
    ({"rest_speed": -0.1}, "rest_speed must be a finite number >= 0"),
    ({"rest_speed": math.inf}, "rest_speed must be a finite number >= 0"),
])
def test_bad_arguments(kwargs, match):
    model = ball_model([FLOOR])
    with pytest.raises(ValueError, match=match):
        ref.solve(scene(model, [0.0, 0.5], [0.0, 0.0], np.zeros((1, 1, 2))), **kwargs)


def test_a_start_behind_a_wall_is_refused():
    model = ball_model([FLOOR])
    with pytest.raises(ValueError, match=r"scene.x0 must lie .* particle 0 at depth -0.01"):
        ref.solve(scene(model, [0.0, -0.01], [0.0, 0.0], np.zeros((1, 1, 2))))


def test_a_scene_without_walls_has_no_contact_record():
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], 1.0)
    b.add_gravity([0.0, -G])
    model = b.finalize()
    r = ref.solve(Scene("free", "", model, np.zeros((1, 2)), np.zeros((1, 2)),
                        np.zeros((4, 1, 2)), 0.05))
    assert r.events == [] and all(c == frozenset() for c in r.contacts)
    assert len(r.contacts) == 5
    assert r.x[-1, 0, 1] == pytest.approx(-0.5 * G * 0.2 ** 2, abs=POS)
