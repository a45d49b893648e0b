"""implicit_euler and auto substeps, piece by piece.

The implicit substep against an independent dense solve: the matrix built here from
finite-difference Jacobians of ``ParticleSystem.forces`` and ``numpy.linalg.solve``; the O(n)
block-tridiagonal path against the banded path; its order; its scratch. The Gershgorin bounds
against the eigenvalues numpy finds for the linearised scene; ``stable_step`` against the closed
forms of the module docstring; argument checks.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem
from particle_gym.physics.forces import Dynamics
from particle_gym.physics.implicit import (
    implicit_euler,
    new_implicit_scratch,
    spring_bandwidth,
)
from particle_gym.physics.lanes import Lanes, new_work
from particle_gym.physics.substeps import (
    auto_substeps,
    frequency_bounds,
    stable_step,
    stiffest_frequency,
)

CHAIN = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)]
GRAPH = CHAIN + [(0, 3), (5, 1), (2, 5)]  # springs between non-neighbours: block bandwidth 4


def random_model(rng, pairs, dim, damping=True, n=6):
    b = ModelBuilder(dim=dim)
    x = rng.uniform(-1.0, 1.0, (n, dim))
    for i in range(n):
        b.add_particle(x[i], rng.uniform(0.1, 2.0), rng.normal(0.0, 1.0, dim))
    for i, j in pairs:
        # rest length 0.8 |x_i - x_j|: every spring stretched, so no clamp is active
        b.add_spring(i, j, stiffness=rng.uniform(10.0, 100.0),
                     damping=rng.uniform(0.1, 1.0) if damping else 0.0,
                     rest_length=0.8 * np.linalg.norm(x[i] - x[j]))
    b.add_gravity(rng.normal(0.0, 5.0, dim))
    b.add_drag(0.3)
    b.add_wind(rng.normal(size=dim), rng.normal(size=dim), frequency=1.3)
    return b.finalize()


def without_damping(model):
    """The same scene with kd = 0 (its df/dx is the elastic part the kernel linearises)."""
    b = ModelBuilder(dim=model.dim)
    for m, x, v in zip(model.particle_mass, model.initial_position, model.initial_velocity,
                       strict=True):
        b.add_particle(x, m, v)
    for (i, j), ks, r in zip(model.spring_ij, model.spring_stiffness, model.spring_rest_length,
                             strict=True):
        b.add_spring(int(i), int(j), stiffness=ks, damping=0.0, rest_length=r)
    for g in model.gravity_acceleration:
        b.add_gravity(g)
    return b.finalize()


def forces(model, x, v, t):
    """The force f (n, d) N on one system at x, v (n, d), time t (s), without control."""
    return ParticleSystem(model).forces(x[None], v[None], np.array([t]))[0].copy()


def fd_jacobian(model, x, v, wrt, t=0.0, eps=1e-6):
    """(n d, n d) central-difference Jacobian of the force with respect to x or v."""
    n, d = x.shape
    jac = np.zeros((n * d, n * d))
    for col in range(n * d):
        dx = np.zeros(n * d)
        dx[col] = eps
        dx = dx.reshape(n, d)
        if wrt == "x":
            fp, fm = forces(model, x + dx, v, t), forces(model, x - dx, v, t)
        else:
            fp, fm = forces(model, x, v + dx, t), forces(model, x, v - dx, t)
        jac[:, col] = (fp - fm).ravel() / (2.0 * eps)
    return jac


@numba.njit
def implicit_euler_from_python(dyn, lanes, h, scratch, width, dim):
    """``implicit_euler`` (compiled for calls from compiled code only) called from Python."""
    implicit_euler(dyn, lanes, h, scratch, numba.literally(width), numba.literally(dim))


def implicit_step(model, x, v, h, band, t=0.4, held=None):
    """One ``physics.implicit.implicit_euler`` substep from (x, v) with the matrix stored for
    block bandwidth ``band`` (any band >= the spring graph's gives the same solve); ``held``
    (n_walls, n) 1.0 for the pairs (wall, particle) the walls hold (default none)."""
    n, d = x.shape
    work, _ = new_work(1, n, d, "rk4", model.spring_ij)
    implicit = new_implicit_scratch(1, n, d, band, model.num_walls)
    scratch = work.block_scratch(0)._replace(implicit=implicit._replace(
        **{f: getattr(implicit, f)[0] for f in implicit._fields if f != "bandwidth"}))
    one = Lanes(x.reshape(n, d, 1).copy(), v.reshape(n, d, 1).copy(), np.zeros((n, d, 1)),
                np.array([t]), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64),
                np.zeros(1, dtype=np.int64))
    dyn = Dynamics.of(model)
    if held is not None:
        dyn = Dynamics.of(model, held.reshape(*held.shape, 1).astype(np.float64),
                          np.array([int(held.sum())] + [0] * (2 * held.size)))
    implicit_euler_from_python(dyn, one, float(h), scratch, 1, d)
    return one.x.reshape(n, d), one.v.reshape(n, d)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("pairs", [CHAIN, GRAPH], ids=["chain", "graph"])
def test_implicit_substep_equals_a_dense_solve_with_fd_jacobians(rng, pairs, dim):
    """(M - h df/dv - h^2 df/dx) dv = h (f0 + h df/dx v0), x1 = x0 + h (v0 + dv), with df/dv of the
    full scene and df/dx of its elastic part (the damping force's df/dx is left out by design)."""
    model = random_model(rng, pairs, dim)
    x, v = model.initial_position, model.initial_velocity
    n = x.shape[0]
    h, t = 0.05, 0.4
    dfdv = fd_jacobian(model, x, v, "v", t)
    dfdx = fd_jacobian(without_damping(model), x, v, "x", t)
    f0 = forces(model, x, v, t)
    mass = np.diag(np.repeat(model.particle_mass, dim))
    dv = np.linalg.solve(mass - h * dfdv - h * h * dfdx, h * (f0.ravel() + h * dfdx @ v.ravel()))
    dv = dv.reshape(n, dim)
    band = spring_bandwidth(model.spring_ij)
    assert band == (1 if pairs is CHAIN else 4)
    # central differences of a smooth force: ~1e-9 relative
    scale = np.abs(dv).max()
    for b in sorted({band, 4, 5}):  # any stored bandwidth >= the graph's gives the same solve
        x1, v1 = implicit_step(model, x, v, h, b, t)
        np.testing.assert_allclose(v1 - v, dv, rtol=0, atol=1e-7 * scale)
        np.testing.assert_allclose(x1, x + h * (v + dv), rtol=0, atol=1e-7 * scale * h)
    assert scale > 0.1


@pytest.mark.parametrize("dim", [2, 3])
def test_chain_block_thomas_equals_the_banded_cholesky(rng, dim):
    model = random_model(rng, CHAIN, dim)
    x, v = model.initial_position, model.initial_velocity
    x_chain, v_chain = implicit_step(model, x, v, 0.3, 1)
    x_band, v_band = implicit_step(model, x, v, 0.3, 2)
    np.testing.assert_allclose(v_chain, v_band, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(x_chain, x_band, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_filtered_solve_is_the_same_in_either_storage(rng, dim):
    """Held particles kept on the floor inside the solve (Baraff & Witkin's filtering): the
    band's filter (any spring graph) gives the chain's block-Thomas filter; both keep the held
    particles that the free solve moves into the floor in its plane (v_y = 0, y = 0), move no
    held particle into it, and let one that is pulled up leave."""
    n = 6
    b = ModelBuilder(dim=dim)
    x = np.zeros((n, dim))
    x[:, 0] = np.arange(n) * 0.3 - 0.75
    x[:, 1] = [0.0, 0.0, 0.2, 0.0, 0.0, 0.4]  # particles 0, 1, 3, 4 on the floor (y = 0)
    v = np.zeros((n, dim))
    v[:, 0] = rng.normal(0.0, 1.0, n)  # sliding along the floor
    v[[2, 5], 1] = rng.normal(0.0, 1.0, 2)
    v[4, 1] = 3.0  # leaving the floor
    for i in range(n):
        b.add_particle(x[i], rng.uniform(0.1, 0.5), v[i])
    for i in range(n - 1):
        b.add_spring(i, i + 1, stiffness=rng.uniform(20.0, 50.0), damping=0.2,
                     rest_length=float(np.linalg.norm(x[i + 1] - x[i])))
    b.add_gravity([0.0, -9.81] + [0.0] * (dim - 2))
    b.add_drag(0.1)
    lower = np.full(dim, -2.0)
    lower[1] = 0.0
    b.add_box(lower, np.full(dim, 2.0), restitution=0.5)
    model = b.finalize()
    floor = int(np.flatnonzero(model.wall_normal[:, 1] == 1.0)[0])  # the plane y = 0
    on_floor = x[:, 1] == 0.0
    held = np.zeros((model.num_walls, n))
    held[floor, on_floor] = 1.0
    h = 0.05
    _, v_free = implicit_step(model, x, v, h, 1)
    into = on_floor & (v_free[:, 1] < 0.0)
    assert into.sum() >= 2  # the free solve moves these into the floor
    x_chain, v_chain = implicit_step(model, x, v, h, 1, held=held)
    np.testing.assert_array_equal(v_chain[into, 1], 0.0)
    np.testing.assert_array_equal(x_chain[into, 1], 0.0)
    assert np.all(v_chain[on_floor, 1] >= 0.0)
    assert v_chain[4, 1] > 0.0 and x_chain[4, 1] > 0.0  # pulled off the floor
    for band in (2, 3):
        x_band, v_band = implicit_step(model, x, v, h, band, held=held)
        np.testing.assert_allclose(v_band, v_chain, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x_band, x_chain, rtol=0, atol=1e-13)
        assert np.all(np.abs(v_band[into, 1]) <= 1e-15)


def test_implicit_euler_is_first_order():
    # two particles on a damped spring along x: u'' = -k u - c u' (k = 2 ks/m, c = 2 kd/m)
    ks, kd, m, u0 = 50.0, 0.4, 0.2, 0.1
    k, c = 2.0 * ks / m, 2.0 * kd / m
    b = ModelBuilder(dim=2)
    b.add_particle([-0.5 * (1.0 + u0), 0.0], m)
    b.add_particle([0.5 * (1.0 + u0), 0.0], m)
    b.add_spring(0, 1, stiffness=ks, damping=kd, rest_length=1.0)
    model = b.finalize()
    g, wd = c / 2.0, math.sqrt(k - c * c / 4.0)
    t = 1.0
    exact = math.exp(-g * t) * (u0 * math.cos(wd * t) + g * u0 / wd * math.sin(wd * t))
    errors = []
    for n in (8000, 16000, 32000):  # asymptotic: successive orders 0.989, 0.995
        system = ParticleSystem(model, integrator="implicit_euler")
        system.step(t / n, n)
        errors.append(abs(system.x[0, 1, 0] - system.x[0, 0, 0] - 1.0 - exact))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print(f"implicit_euler errors {errors}, orders {orders}")
    np.testing.assert_allclose(orders, 1.0, atol=0.05)
    assert INTEGRATORS["implicit_euler"].order == 1


def test_scratch_for_a_spring_graph_that_is_not_a_chain(rng):
    model = random_model(rng, GRAPH, 3)
    n = model.num_particles
    # the band of a graph of block bandwidth 4: d (b + 1) rows of n d; a chain stores none
    work, _ = new_work(1, n, 3, "implicit_euler", model.spring_ij)
    assert work.implicit.band.shape == (1, 3 * 5, n * 3)
    assert work.implicit.bandwidth == 4
    chain, _ = new_work(1, n, 3, "implicit_euler", model.spring_ij[:5])
    assert chain.implicit.bandwidth == 1
    assert new_work(1, n, 3, "rk4", model.spring_ij)[0].implicit.rhs.size == 0
    system = ParticleSystem(model, integrator="implicit_euler")  # allocates what it needs
    system.step(0.01, 10)
    assert np.all(np.isfinite(system.x))


# --- the bounds of substeps.py ----------------------------------------------------------------

@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("pairs", [CHAIN, GRAPH], ids=["chain", "graph"])
def test_gershgorin_bounds_hold_for_the_linearised_scene(rng, pairs, dim):
    """omega_max^2 >= every eigenvalue of M^-1/2 K M^-1/2 (K = -df/dx, elastic part) and the
    damping bounds enclose the eigenvalues of M^-1/2 C M^-1/2 (C = -df/dv)."""
    model = random_model(rng, pairs, dim)
    x, v = model.initial_position, model.initial_velocity
    inv_sqrt_m = np.repeat(model.particle_mass, dim) ** -0.5
    stiff = -fd_jacobian(without_damping(model), x, v, "x") * np.outer(inv_sqrt_m, inv_sqrt_m)
    damp = -fd_jacobian(model, x, v, "v") * np.outer(inv_sqrt_m, inv_sqrt_m)
    bounds = frequency_bounds(model)
    k_max = np.linalg.eigvalsh(0.5 * (stiff + stiff.T)).max()
    c_eig = np.linalg.eigvalsh(0.5 * (damp + damp.T))
    print(f"omega_max {math.sqrt(k_max):.3f} <= bound {bounds.omega_max:.3f}; damping "
          f"[{c_eig.min():.3f}, {c_eig.max():.3f}] in [{bounds.damping_min:.3f}, "
          f"{bounds.damping_max:.3f}]")
    assert k_max <= bounds.omega_max ** 2 * (1.0 + 1e-6)
    assert bounds.omega_max ** 2 < 4.0 * k_max  # and not absurdly loose
    assert bounds.damping_min * (1.0 - 1e-6) <= c_eig.min()
    assert c_eig.max() <= bounds.damping_max * (1.0 + 1e-6)
    assert stiffest_frequency(model) == bounds.omega_max


def test_attractor_adds_its_largest_gradient():
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], 0.5)
    b.add_attractor([0.0, 0.0], strength=2.0, softening=0.1)
    # at the centre the acceleration gradient is -s/e^3 I: omega^2 = 2 / 1e-3
    assert stiffest_frequency(b.finalize()) == pytest.approx(math.sqrt(2.0 / 1e-3), rel=1e-12)


def two_particles(ks, kd=0.0, drag=0.0, m=1.0):
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], m)
    b.add_particle([1.0, 0.0], m)
    b.add_spring(0, 1, stiffness=ks, damping=kd)
    if drag:
        b.add_drag(drag)
    return b.finalize()


def test_stable_step_matches_the_closed_forms():
    model = two_particles(50.0, kd=2.0, drag=0.3)
    bounds = frequency_bounds(model)
    w, cmax, cmin = bounds.omega_max, bounds.damping_max, bounds.damping_min
    assert (w, cmax, cmin) == pytest.approx((10.0, 4.3, 0.3))
    # semi-implicit Euler: (h w)^2 + 2 h c <= 4 at the corner (w, c_max)
    assert stable_step("semi_implicit_euler", bounds) == pytest.approx(
        4.0 / (cmax + math.sqrt(cmax ** 2 + 4.0 * w ** 2)), rel=1e-6)
    # explicit Euler: h w^2 <= c_min and h c_max <= 2
    assert stable_step("euler", bounds) == pytest.approx(min(cmin / w ** 2, 2.0 / cmax),
                                                         rel=1e-6)
    # pure damping (a particle with drag): real-axis limits 2 (euler, semi-implicit, midpoint),
    # 2.785 (rk4), 1 (verlet, which evaluates damping at v + h a)
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], 2.0)
    b.add_drag(6.0)
    drag_only = frequency_bounds(b.finalize())
    for name, limit in (("euler", 2.0), ("semi_implicit_euler", 2.0), ("midpoint", 2.0),
                        ("rk4", 2.785293563), ("verlet", 1.0)):
        assert stable_step(name, drag_only) * 3.0 == pytest.approx(limit, rel=1e-6), name
    assert stable_step("implicit_euler", bounds) == math.inf
    # nothing stiff, nothing damped: any step
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], 1.0)
    b.add_gravity([0.0, -9.81])
    free = b.finalize()
    assert all(stable_step(name, frequency_bounds(free)) == math.inf for name in INTEGRATORS)
    assert all(auto_substeps(free, name, 0.05) == 1 for name in INTEGRATORS)


def test_auto_substeps_counts():
    # undamped spring, omega = 10 rad/s, ctrl_dt = 0.05 s, safety 0.5:
    # rk4 h <= 0.5 * 2.83 / 10 -> ceil(0.05 / 0.1414) = 1; at ks = 5e4 omega = 316: 12
    assert auto_substeps(two_particles(50.0), "rk4", 0.05) == 1
    assert auto_substeps(two_particles(5e4), "rk4", 0.05) == math.ceil(
        0.05 * math.sqrt(1e5) / (0.5 * 2.0 * math.sqrt(2.0)))
    assert auto_substeps(two_particles(5e4), "verlet", 0.05) == math.ceil(
        0.05 * math.sqrt(1e5) / (0.5 * 2.0))
    # stable at every step, and the walls are inside its solve: one substep
    assert auto_substeps(two_particles(5e4), "implicit_euler", 0.05) == 1
    assert auto_substeps(two_particles(5e4), "rk4", 0.05, safety=1.0) < auto_substeps(
        two_particles(5e4), "rk4", 0.05)


@pytest.mark.parametrize("name", ["euler", "midpoint"])
def test_auto_substeps_refuses_when_no_step_is_stable(name):
    with pytest.raises(ValueError, match=f"{name} is unstable at every step size"):
        auto_substeps(two_particles(50.0), name, 0.05)
    with pytest.raises(ValueError, match="more than max_substeps = 10"):
        auto_substeps(two_particles(5e4, drag=0.1), name, 0.05, max_substeps=10)


@pytest.mark.parametrize("kwargs, message", [
    (dict(integrator="rk5"), "integrator must be one of"),
    (dict(ctrl_dt=0.0), "ctrl_dt must be in"),
    (dict(safety=1.5), "safety must be in"),
    (dict(safety=0.0), "safety must be in"),
    (dict(max_substeps=0), "max_substeps must be an integer"),
])
def test_auto_substeps_argument_checks(kwargs, message):
    args = dict(model=two_particles(50.0), integrator="rk4", ctrl_dt=0.05) | kwargs
    with pytest.raises(ValueError, match=message):
        auto_substeps(**args)
