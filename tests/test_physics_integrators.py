"""Integrators against closed forms (measured convergence orders) and the solver interface against
``scipy.integrate.solve_ivp`` (DOP853, rtol = atol = 1e-12).

The order is the least-squares slope of log(error) against log(h) over a few step sizes halving
in turn, chosen per method so that the error is in the asymptotic regime (successive ratios
steady) and well above round-off (the smallest error asserted > 1e-11).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem, lanes
from particle_gym.physics.lanes import LANE_WIDTH, lane_width

# ------------------------------------------------------------------------------------------------
# (a) two particles on a damped spring, moving along a tilted line in 3-D. The stretch
#     u = |x1 - x2| - r obeys  mu u'' + kd u' + ks u = 0  (mu = m1 m2/(m1 + m2)), a damped
#     oscillator; the centre of mass moves uniformly. No gravity, drag or walls.
M1, M2, KS, KD, REST = 0.3, 0.7, 20.0, 0.4, 1.0
AXIS = np.array([1.0, 2.0, 2.0]) / 3.0
U0, DU0 = 0.2, -0.5  # initial stretch (m) and its rate (m/s); |u| < REST keeps |x1 - x2| > 0
XCM0, VCM = np.array([0.1, 0.2, -0.3]), np.array([0.3, -0.1, 0.2])
T_END = 2.0


def oscillator_model(damping: float = KD):
    m = M1 + M2
    b = ModelBuilder(dim=3)
    # x1 = xcm + (m2/m) l AXIS, x2 = xcm - (m1/m) l AXIS with l = REST + u
    b.add_particle(XCM0 + M2 / m * (REST + U0) * AXIS, M1, VCM + M2 / m * DU0 * AXIS)
    b.add_particle(XCM0 - M1 / m * (REST + U0) * AXIS, M2, VCM - M1 / m * DU0 * AXIS)
    b.add_spring(0, 1, stiffness=KS, damping=damping, rest_length=REST)
    return b.finalize()


def oscillator_exact(t: float, damping: float = KD):
    """(x, v), each (2, 3): u = e^{-g t}(A cos wd t + B sin wd t), g = kd/(2 mu),
    wd = sqrt(ks/mu - g^2), A = u0, B = (u0' + g u0)/wd."""
    m = M1 + M2
    mu = M1 * M2 / m
    g = damping / (2.0 * mu)
    wd = math.sqrt(KS / mu - g * g)
    a, b = U0, (DU0 + g * U0) / wd
    decay = math.exp(-g * t)
    u = decay * (a * math.cos(wd * t) + b * math.sin(wd * t))
    du = -g * u + decay * wd * (-a * math.sin(wd * t) + b * math.cos(wd * t))
    xcm = XCM0 + VCM * t
    x = np.array([xcm + M2 / m * (REST + u) * AXIS, xcm - M1 / m * (REST + u) * AXIS])
    v = np.array([VCM + M2 / m * du * AXIS, VCM - M1 / m * du * AXIS])
    return x, v


# (b) a projectile with linear drag: m v' = m G - k v, so with v_inf = m G / k,
#     v(t) = v_inf + (v0 - v_inf) e^{-k t/m},
#     x(t) = x0 + v_inf t + (v0 - v_inf) (m/k) (1 - e^{-k t/m}).
MP, KDRAG = 0.5, 0.8
G = np.array([0.0, -9.81])
X0, V0 = np.array([0.0, 1.0]), np.array([4.0, 6.0])


def projectile_model():
    b = ModelBuilder(dim=2)
    b.add_particle(X0, MP, V0)
    b.add_gravity(G)
    b.add_drag(KDRAG)
    return b.finalize()


def projectile_exact(t: float):
    v_inf = MP * G / KDRAG
    decay = math.exp(-KDRAG * t / MP)
    x = X0 + v_inf * t + (V0 - v_inf) * (MP / KDRAG) * (1.0 - decay)
    v = v_inf + (V0 - v_inf) * decay
    return x[None], v[None]


def final_errors(model, exact, integrator, substeps):
    """Max-norm error in (x, v) at T_END after ``n`` substeps of T_END/n in one step call."""
    x_ref, v_ref = exact(T_END)
    errors = []
    for n in substeps:
        system = ParticleSystem(model, 1, integrator)
        system.step(T_END / n, n)
        assert system.t[0] == pytest.approx(T_END, rel=1e-12)
        errors.append(max(np.abs(system.x[0] - x_ref).max(), np.abs(system.v[0] - v_ref).max()))
    return np.array(errors)


def measured_order(substeps, errors) -> float:
    h = T_END / np.asarray(substeps, dtype=float)
    return float(np.polyfit(np.log(h), np.log(errors), 1)[0])


# substep counts per method: first-order methods need small h*omega to be asymptotic
# (omega_d = 9.7 rad/s); rk4 stays coarser so that its error stays far above round-off
# (on the smoother projectile its error is 3e-12 already at n = 800); at n = 100 the
# oscillator is still pre-asymptotic for rk4 (successive slopes 4.3, 4.2, 4.1, ...).
SUBSTEPS = {
    "euler": [1600, 3200, 6400, 12800],
    "semi_implicit_euler": [400, 800, 1600, 3200],
    "midpoint": [200, 400, 800, 1600],
    "rk4": [200, 400, 800, 1600],
    "verlet": [200, 400, 800, 1600],
    "implicit_euler": [1600, 3200, 6400, 12800],
}
SUBSTEPS_PROJECTILE_RK4 = [25, 50, 100, 200]
EXPECTED = {"euler": 1, "semi_implicit_euler": 1, "midpoint": 2, "rk4": 4, "verlet": 2,
            "implicit_euler": 1}


def test_every_integrator_has_a_measured_order():
    # a new integrator needs its expected order (and substeps) here, so that it gets measured
    assert set(INTEGRATORS) == set(EXPECTED)


@pytest.mark.parametrize("integrator", list(EXPECTED))
@pytest.mark.parametrize("problem", ["damped_oscillator", "projectile_with_drag"])
def test_convergence_order(problem, integrator):
    model, exact = {
        "damped_oscillator": (oscillator_model(), oscillator_exact),
        "projectile_with_drag": (projectile_model(), projectile_exact),
    }[problem]
    substeps = SUBSTEPS[integrator]
    if (problem, integrator) == ("projectile_with_drag", "rk4"):
        substeps = SUBSTEPS_PROJECTILE_RK4
    errors = final_errors(model, exact, integrator, substeps)
    order = measured_order(substeps, errors)
    print(f"{problem} {integrator}: errors {errors}, order {order:.3f}")
    assert np.all(np.diff(errors) < 0), errors
    assert errors.min() > 1e-11, "round-off regime: take larger steps"
    assert abs(order - EXPECTED[integrator]) <= 0.2, (order, errors)
    assert INTEGRATORS[integrator].order == EXPECTED[integrator]


def test_verlet_is_second_order_without_velocity_dependent_forces():
    # undamped spring: kd = 0, so the only force depends on positions alone (Verlet proper)
    substeps = SUBSTEPS["verlet"]
    errors = final_errors(oscillator_model(0.0), lambda t: oscillator_exact(t, 0.0), "verlet",
                          substeps)
    order = measured_order(substeps, errors)
    print(f"undamped oscillator verlet: errors {errors}, order {order:.3f}")
    assert errors.min() > 1e-11
    assert abs(order - 2.0) <= 0.2, (order, errors)


# ------------------------------------------------------------------------------------------------
# The solver interface: dim, get_state / set_state, deriv_eval.

def interface_system(chain_builder, dim):
    """A 5-particle chain with gravity, drag, springs (one between non-neighbours), an
    attractor, a wind and a constant control force; no walls (solve_ivp cannot handle the
    velocity jumps of a bounce)."""
    model = chain_builder(dim, 5, walls=False).finalize()
    system = ParticleSystem(model, 1, "rk4")
    rng = np.random.default_rng(7 + dim)
    system.v[:] = rng.normal(0.0, 0.5, system.v.shape)
    system.control[:] = rng.normal(0.0, 0.2, system.control.shape)
    return system


def test_state_layout_and_round_trip(chain_builder, rng):
    model = chain_builder(3, 4).finalize()
    system = ParticleSystem(model, num_envs=3)
    n, d = 4, 3
    assert system.dim == 2 * n * d
    system.x[:] = rng.normal(size=system.x.shape)
    system.v[:] = rng.normal(size=system.v.shape)
    y = system.get_state()
    assert y.shape == (3, system.dim)
    # y = [x.ravel(), v.ravel()] per system
    np.testing.assert_array_equal(y[1, : n * d], system.x[1].ravel())
    np.testing.assert_array_equal(y[1, n * d:], system.v[1].ravel())
    y_new = rng.normal(size=y.shape)
    system.set_state(y_new, t=0.25)
    np.testing.assert_array_equal(system.get_state(), y_new)
    np.testing.assert_array_equal(system.t, 0.25)
    # get_state is a copy, not a view into the state
    y_copy = system.get_state()
    y_copy[:] = 0.0
    np.testing.assert_array_equal(system.get_state(), y_new)


def test_deriv_eval_is_v_and_f_over_m_and_leaves_state_alone(chain_builder, rng):
    system = interface_system(chain_builder, 2)
    y0 = system.get_state()[0]
    y = y0 + rng.normal(0.0, 0.05, y0.shape)
    dydt = system.deriv_eval(y, 0.3)
    half = system.dim // 2
    assert dydt.shape == y.shape
    np.testing.assert_array_equal(dydt[:half], y[half:])  # dx/dt = v
    np.testing.assert_array_equal(system.get_state()[0], y0)  # evaluating moves nothing
    # the default evaluates at the current state and time
    system.set_state(y, t=0.3)
    np.testing.assert_array_equal(system.deriv_eval()[0], dydt)
    # time enters through the wind only: f(t1) - f(t2) = amp (sin(w t1 + p) - sin(w t2 + p))
    (amp,), (w,), (p,) = (system.model.wind_amplitude, system.model.wind_angular_frequency,
                          system.model.wind_phase)
    diff = system.deriv_eval(y, 0.3)[half:] - system.deriv_eval(y, 1.1)[half:]
    expected = (amp[None] * (math.sin(w * 0.3 + p) - math.sin(w * 1.1 + p))
                / system.model.particle_mass[:, None])
    np.testing.assert_allclose(diff, expected.ravel(), rtol=1e-10, atol=1e-13)


def test_deriv_eval_is_bound_once_and_follows_a_replaced_control(chain_builder, monkeypatch):
    """After the first call, a derivative evaluation calls the compiled entry point directly
    (numba's dispatch from Python retypes the function at every call to learn that d is
    compiled in); a control array put in place of the old one is the one used."""
    system = interface_system(chain_builder, 2)
    y = system.get_state()[0]
    first = system.deriv_eval(y, 0.3)

    def no_dispatch(*args, **kwargs):
        raise AssertionError("deriv_eval went through numba's dispatcher")

    monkeypatch.setattr(type(lanes.batch_accelerations), "_compile_for_args", no_dispatch)
    np.testing.assert_array_equal(system.deriv_eval(y, 0.3), first)
    monkeypatch.undo()
    half = system.dim // 2
    push = np.zeros_like(system.control)
    push[0, 2, 1] = 0.5  # N, on particle 2 along y
    system.control = system.control + push
    dv = system.deriv_eval(y, 0.3)[half:] - first[half:]
    expected = (push[0] / system.model.particle_mass[:, None]).ravel()
    np.testing.assert_allclose(dv, expected, rtol=1e-12, atol=1e-15)


def test_euler_and_rk4_written_on_the_interface_equal_step(chain_builder):
    """The package's step() is the textbook method applied to deriv_eval (no walls)."""
    system = interface_system(chain_builder, 3)
    y0, t0, h = system.get_state()[0], 0.2, 1e-2
    f = system.deriv_eval

    def one_step(method):
        s = ParticleSystem(system.model, 1, method)
        s.control[:] = system.control
        s.set_state(y0, t0)
        s.step(h, 1)
        return s.get_state()[0]

    # euler: y1 = y0 + h f(y0, t0)
    np.testing.assert_allclose(one_step("euler"), y0 + h * f(y0, t0), rtol=1e-14, atol=1e-14)
    # rk4: y1 = y0 + h/6 (k1 + 2 k2 + 2 k3 + k4)
    k1 = f(y0, t0)
    k2 = f(y0 + 0.5 * h * k1, t0 + 0.5 * h)
    k3 = f(y0 + 0.5 * h * k2, t0 + 0.5 * h)
    k4 = f(y0 + h * k3, t0 + h)
    np.testing.assert_allclose(one_step("rk4"), y0 + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4),
                               rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("dim", [2, 3])
def test_solve_ivp_drives_the_interface_and_agrees_with_rk4(chain_builder, dim):
    system = interface_system(chain_builder, dim)
    y0 = system.get_state()[0].copy()
    t_end = 1.0
    ref = solve_ivp(lambda t, y: system.deriv_eval(y, t), (0.0, t_end), y0, method="DOP853",
                    rtol=1e-12, atol=1e-12)
    assert ref.success
    y_ref = ref.y[:, -1]
    assert np.abs(y_ref - y0).max() > 0.5  # the scene really moves
    finals = {}
    for n in (200, 400, 800, 1600):
        system.set_state(y0, t=0.0)
        system.step(t_end / n, n)
        assert system.t[0] == pytest.approx(t_end, rel=1e-12)
        finals[n] = system.get_state()[0]
    errors = np.array([np.abs(finals[n] - y_ref).max() for n in (200, 400, 800)])
    order = float(np.log2(errors[:-1] / errors[1:]).mean())
    print(f"dim {dim}: rk4 vs DOP853 errors {errors}, order {order:.3f}")
    # the difference is rk4's own truncation error: it falls 16x per halving of h ...
    assert abs(order - 4.0) <= 0.2, errors
    # ... at |y| ~ 10 it is below 1e-7 at h = 1/800 s ...
    assert errors[-1] < 1e-7
    # ... and Richardson extrapolation (16 y_{h/2} - y_h)/15 cancels the h^4 term, leaving a
    # difference at the level of DOP853's own tolerance (measured 2.8e-11 in 2-D and 3-D)
    extrapolated = (16.0 * finals[1600] - finals[800]) / 15.0
    print(f"Richardson-extrapolated rk4 vs DOP853: {np.abs(extrapolated - y_ref).max():.2e}")
    assert np.abs(extrapolated - y_ref).max() < 1e-9


# ------------------------------------------------------------------------------------------------
# A batch is a loop of single systems, bit for bit.

# 6 envs: one-lane blocks; LANE_WIDTH + 5: a full block and a padded one (lanes.py, "Lanes")
@pytest.mark.parametrize("num_envs", [6, LANE_WIDTH + 5])
@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("method", list(INTEGRATORS))
def test_batch_equals_loop_of_single_systems_bitwise(chain_builder, rng, method, parallel,
                                                     num_envs):
    model = chain_builder(2, 5).finalize()  # every force type and a box
    batch = ParticleSystem(model, num_envs, method, parallel=parallel, speed_limit=50.0)
    # a different state, time and control per env; fast enough that walls are hit
    batch.x[:] += rng.normal(0.0, 0.1, batch.x.shape)
    batch.v[:] = rng.normal(0.0, 4.0, batch.v.shape)
    batch.t[:] = rng.uniform(0.0, 1.0, num_envs)
    batch.control[:] = rng.normal(0.0, 0.3, batch.control.shape)
    batch.v[-1] *= 30.0  # the last env goes over the speed limit
    singles = []
    for e in range(num_envs):
        single = ParticleSystem(model, 1, method, parallel=False, speed_limit=50.0)
        single.x[0], single.v[0], single.t[0] = batch.x[e], batch.v[e], batch.t[e]
        single.control[0] = batch.control[e]
        singles.append(single)
    contacts = 0
    for _ in range(5):
        batch.step(2e-3, 7)
        for single in singles:
            single.step(2e-3, 7)
        for e, single in enumerate(singles):
            for name in ("x", "v", "t", "contacts", "healthy"):
                np.testing.assert_array_equal(getattr(batch, name)[e], getattr(single, name)[0],
                                              err_msg=f"{name}, env {e}", strict=True)
        contacts += int(batch.contacts.sum())
    assert contacts > 0  # the comparison covers wall impacts too
    assert not batch.healthy[-1] and batch.healthy[:-1].all()
    # the envs really differ from one another
    assert len({batch.x[e].tobytes() for e in range(num_envs)}) == num_envs


def test_parallel_auto_needs_two_blocks_of_lanes(chain_builder):
    # threads share out blocks of lanes; one block (here up to LANE_WIDTH envs) stays serial
    model = chain_builder(2, 4).finalize()
    width = LANE_WIDTH
    assert lane_width(width // 2 - 1, "rk4") == 1
    assert lane_width(width // 2, "rk4") == width
    assert lane_width(1024, "implicit_euler") == 1
    assert not ParticleSystem(model, width, "rk4").parallel
    assert ParticleSystem(model, width + 1, "rk4").parallel
    assert ParticleSystem(model, 64, "implicit_euler").parallel  # 64 one-system blocks


def test_step_after_a_state_array_is_replaced(chain_builder, rng):
    # ParticleSystem binds its compiled step to its arrays; a replaced array must be stepped too
    model = chain_builder(2, 4).finalize()
    a = ParticleSystem(model, 3, "rk4")
    b = ParticleSystem(model, 3, "rk4")
    a.step(1e-3, 2)  # binds
    x_new = a.x + rng.normal(0.0, 0.01, a.x.shape)
    a.x = x_new.copy()
    b.x[:] = x_new
    b.v[:] = a.v
    b.t[:] = a.t
    a.step(1e-3, 5)
    b.step(1e-3, 5)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.v, b.v)
