"""The stability battery: hard scenes neither explode nor lie.

1. thresholds of h*omega on a linear two-particle spring; 2. substeps="auto" is stable from
ks/m = 1e2 to 1e8 and mass ratios 1 to 1e3; 3. long hanging chains match their static
solution; 4. damping extremes against the closed form; 5. degenerate springs; 6. energy over
1e5 steps; 7. free fall and projectile with drag; 8. collisions (bounce heights, no particle
behind a wall, resting on the floor, kinetic energy after an impact); 9. every integrator through
the env on the stiff scene with substeps="auto".

The independent references: closed forms of the linear oscillator (also of each method's
discrete energy factor |R|^2 per step), of free fall, of the projectile with drag, of bounce
heights k_r^(2n) h0, and the static equilibrium of a hanging chain solved here from the force
balance alone.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from scipy.optimize import brentq

from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem
from particle_gym.physics.forces import Dynamics
from particle_gym.physics.implicit import assemble
from particle_gym.physics.lanes import Lanes, new_work
from particle_gym.physics.substeps import (
    amplification,
    auto_substeps,
    frequency_bounds,
    stable_step,
)

ALL = list(INTEGRATORS)
EXPLICIT_WITH_LIMIT = {"semi_implicit_euler": 2.0, "verlet": 2.0, "rk4": 2.0 * math.sqrt(2.0)}


# --- a linear two-particle spring ------------------------------------------------------------
# Two particles of mass m on the x axis, centre of mass at rest. The stretch u = L - r obeys
# mu u'' = -ks u - kd u' - (drag mu/m) u' (mu = m/2), linear while L > 0: k = 2 ks/m,
# c = (2 kd + drag)/m.

def spring_pair(ks: float, m: float = 1.0, kd: float = 0.0, drag: float = 0.0,
                rest: float = 1.0, u0: float = 0.1, du0: float = 0.0):
    b = ModelBuilder(dim=2)
    half = 0.5 * (rest + u0)
    b.add_particle([-half, 0.0], m, [-0.5 * du0, 0.0])
    b.add_particle([half, 0.0], m, [0.5 * du0, 0.0])
    b.add_spring(0, 1, stiffness=ks, damping=kd, rest_length=rest)
    if drag:
        b.add_drag(drag)
    return b.finalize()


def stretch(system: ParticleSystem, rest: float = 1.0):
    """(u, u') of env 0."""
    x, v = system.x[0], system.v[0]
    return x[1, 0] - x[0, 0] - rest, v[1, 0] - v[0, 0]


def oscillator_energy(system: ParticleSystem) -> float:
    return float(system.energy()[0].sum())


def energies(system: ParticleSystem, h: float, steps: int) -> np.ndarray:
    out = np.empty(steps + 1)
    out[0] = oscillator_energy(system)
    for i in range(steps):
        system.step(h, 1)
        out[i + 1] = oscillator_energy(system) if np.all(np.isfinite(system.x)) else np.inf
    return out


def energy_bound(integrator: str, z: float) -> float:
    """Largest E/E0 on the undamped spring at h omega = z, from each method's invariant:
    semi-implicit Euler conserves Q = v^2 + w^2 x^2 - h w^2 x v, so E/E0 <= (1 + z/2)/(1 - z/2);
    velocity Verlet conserves v^2 + (1 - z^2/4) w^2 x^2, so E/E0 <= 1/(1 - z^2/4); RK4 inside its
    limit has |R(iz)| <= 1."""
    return {"semi_implicit_euler": (1.0 + z / 2.0) / (1.0 - z / 2.0),
            "verlet": 1.0 / (1.0 - z * z / 4.0), "rk4": 1.0}[integrator]


# --- 1. thresholds ---------------------------------------------------------------------------

@pytest.mark.parametrize("integrator", list(EXPLICIT_WITH_LIMIT))
def test_1_threshold_of_each_explicit_integrator(integrator):
    ks, m = 50.0, 0.2
    omega = math.sqrt(2.0 * ks / m)
    limit = EXPLICIT_WITH_LIMIT[integrator]
    assert INTEGRATORS[integrator].stability_limit == pytest.approx(limit)
    # the Gershgorin bound is exact for two equal masses, and the step it allows is the limit
    bounds = frequency_bounds(spring_pair(ks, m))
    assert bounds.omega_max == pytest.approx(omega, rel=1e-12)
    assert stable_step(integrator, bounds) * omega == pytest.approx(limit, rel=1e-6)
    for factor in (0.95, 1.05):
        # u0 = 1e-4 r: the motion stays linear (L > 0) while the energy grows 1e6-fold
        system = ParticleSystem(spring_pair(ks, m, u0=1e-4), integrator=integrator)
        e = energies(system, factor * limit / omega, 3000)
        if factor < 1.0:
            # stable: finite and within the bound the method's invariant gives (see test 6)
            assert np.all(np.isfinite(e))
            assert e.max() <= e[0] * energy_bound(integrator, factor * limit) * (1.0 + 1e-9)
        else:
            grown = np.where(np.isfinite(e), e, np.inf).max()  # overflow counts as growth
            assert grown > 1e6 * e[0], grown / e[0]


def test_1_explicit_euler_and_midpoint_grow_at_every_step_size():
    # no stable interval on the imaginary axis: the energy of the undamped spring grows by exactly
    # |R(i z)|^2 per step, 1 + z^2 (euler) and 1 + z^4/4 (midpoint), already at z = h omega = 0.05
    ks, m = 50.0, 0.2
    omega = math.sqrt(2.0 * ks / m)
    z, steps = 0.05, 4000
    for integrator, factor in (("euler", 1.0 + z * z), ("midpoint", 1.0 + z ** 4 / 4.0)):
        assert INTEGRATORS[integrator].stability_limit == 0.0
        assert stable_step(integrator, frequency_bounds(spring_pair(ks, m))) == 0.0
        system = ParticleSystem(spring_pair(ks, m, u0=1e-4), integrator=integrator)
        e = energies(system, z / omega, steps)
        assert np.all(np.diff(e) > 0.0)
        assert e[-1] / e[0] == pytest.approx(factor ** steps, rel=1e-9)


@pytest.mark.parametrize("z", [1.0, 100.0])
def test_1_implicit_euler_never_diverges(z):
    # backward Euler on the undamped spring: energy factor 1/(1 + z^2) per step, at every z
    ks, m = 50.0, 0.2
    omega = math.sqrt(2.0 * ks / m)
    system = ParticleSystem(spring_pair(ks, m), integrator="implicit_euler")
    e = energies(system, z / omega, 3)  # (at z = 100 the energy is at 1e-12 E0 after 3 steps)
    np.testing.assert_allclose(e[1:] / e[0], (1.0 + z * z) ** -np.arange(1.0, 4.0), rtol=1e-7)
    e = energies(system, z / omega, 1000)
    assert np.all(np.isfinite(e)) and e.max() <= e[0]


@pytest.mark.parametrize("integrator", ALL)
def test_1_kernels_step_as_the_matrices_auto_substeps_analyses(integrator):
    """``substeps.amplification`` is the one-step map of the kernel itself (damped, with drag),
    so the stability limits ``auto_substeps`` derives from it hold for the code that runs."""
    ks, m, kd, drag, h, n = 50.0, 0.2, 0.3, 0.1, 0.013, 40
    k, c = 2.0 * ks / m, (2.0 * kd + drag) / m
    system = ParticleSystem(spring_pair(ks, m, kd, drag, u0=0.1, du0=-0.4), integrator=integrator)
    u0, du0 = stretch(system)
    system.step(h, n)  # one call: verlet keeps its stored acceleration across the substeps
    g = np.linalg.matrix_power(amplification(integrator, h, k, c), n)
    state = np.array([u0, du0] + ([-k * u0 - c * du0] if integrator == "verlet" else []))
    expected = g @ state
    np.testing.assert_allclose(stretch(system), expected[:2], rtol=1e-9, atol=1e-12)


# --- 2. auto substeps ------------------------------------------------------------------------

def mixed_chain(stiffness_over_mass: float, mass_ratio: float, damped: bool, rng):
    """Six particles in a zigzag, masses alternating m and mass_ratio * m (m = 0.05 kg),
    ks = stiffness_over_mass * m; positions and velocities perturbed at random."""
    m = 0.05
    ks = stiffness_over_mass * m
    b = ModelBuilder(dim=2)
    for i in range(6):
        x = np.array([0.1 * i, 0.03 * (i % 2)]) + rng.uniform(-0.005, 0.005, 2)
        b.add_particle(x, m * (mass_ratio if i % 2 else 1.0), rng.normal(0.0, 0.1, 2))
    for i in range(5):
        # damping ratio ~0.05 for the light pairs when damped
        kd = 0.1 * math.sqrt(ks * m / 2.0) if damped else 0.0
        b.add_spring(i, i + 1, stiffness=ks, damping=kd,
                     rest_length=0.1 * math.hypot(1.0, 0.3))
    if damped:
        b.add_drag(0.05 * m)  # 1/s on the light particles
    return b.finalize()


@pytest.mark.parametrize("damped", [False, True])
@pytest.mark.parametrize("mass_ratio", [1.0, 1e3])
@pytest.mark.parametrize("stiffness_over_mass", [1e2, 1e4, 1e6, 1e8])
def test_2_auto_substeps_is_never_unstable(rng, stiffness_over_mass, mass_ratio, damped):
    model = mixed_chain(stiffness_over_mass, mass_ratio, damped, rng)
    ctrl_dt, actions = 0.02, 40
    ran = []
    for integrator in ALL:
        try:
            substeps = auto_substeps(model, integrator, ctrl_dt)
        except ValueError as err:
            # only the methods without an imaginary-axis interval may refuse: without drag, or
            # when drag alone would need more than max_substeps
            assert integrator in ("euler", "midpoint"), err
            assert "semi_implicit_euler, verlet, rk4 or implicit_euler" in str(err)
            continue
        system = ParticleSystem(model, integrator=integrator)
        e0 = oscillator_energy(system)
        worst = 0.0
        for _ in range(actions):
            system.step(ctrl_dt / substeps, substeps)
            assert np.all(np.isfinite(system.x)) and np.all(np.isfinite(system.v)), integrator
            worst = max(worst, oscillator_energy(system) / e0)
        # no work is done on the system: dissipative methods keep E <= E0; a symplectic method's
        # energy oscillates within (1 + z/2)/(1 - z/2) E0 <= 3 E0 at z = h omega <= 1 (safety 0.5)
        assert worst <= 3.0, (integrator, substeps, worst)
        ran.append(integrator)
    assert {"semi_implicit_euler", "verlet", "rk4", "implicit_euler"} <= set(ran)
    if damped and stiffness_over_mass <= 1e4 and mass_ratio == 1.0:
        # drag makes them stable at some step (with heavy particles, drag/m_max is too weak)
        assert {"euler", "midpoint"} <= set(ran)


# --- 3. long hanging chains --------------------------------------------------------------------
# Anchors are particles of 1e12 kg whose control force cancels their weight and the chain's pull
# at equilibrium, so the static solution below is an exact equilibrium of the model.

M_ANCHOR, M_LINK, KS_LINK, KD_LINK, REST_LINK, G = 1e12, 0.01, 1e5, 0.05, 0.05, 9.81
DRAG_LINK = 0.05  # c/m = 5 1/s settles the slow modes within seconds


def vertical_chain(n: int):
    """Particle 0 an anchor, n - 1 links hanging straight down, unstretched at first.
    Static solution: spring i carries the weight of the n - 1 - i links below it."""
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], M_ANCHOR)
    for i in range(1, n):
        b.add_particle([0.0, -i * REST_LINK], M_LINK)
    for i in range(n - 1):
        b.add_spring(i, i + 1, KS_LINK, KD_LINK, REST_LINK)
    b.add_gravity([0.0, -G])
    b.add_drag(DRAG_LINK)
    tension = np.arange(n - 1, 0, -1) * M_LINK * G
    y = np.concatenate([[0.0], -np.cumsum(REST_LINK + tension / KS_LINK)])
    x_static = np.stack([np.zeros(n), y], axis=1)
    ctrl = np.zeros((n, 2))
    ctrl[0, 1] = M_ANCHOR * G + tension[0]
    return b.finalize(), x_static, ctrl


def suspended_chain(n: int, span_fraction: float = 0.8):
    """Anchors 0 and n - 1 at the same height, span_fraction of the chain's rest length apart.

    Static solution (discrete elastic catenary): the tension on particle i from spring i is
    t_i = (H, -V0 + i m g) with V0 = (n - 2) m g / 2; spring i has length r + |t_i|/ks along t_i;
    H solves sum_i (r + |t_i|/ks) H/|t_i| = span.
    """
    span = span_fraction * (n - 1) * REST_LINK
    i = np.arange(n - 1)
    v0 = (n - 2) * M_LINK * G / 2.0

    def segments(h_tension):
        t = np.stack([np.full(n - 1, h_tension), -v0 + i * M_LINK * G], axis=1)
        norm = np.linalg.norm(t, axis=1)
        return t, (REST_LINK + norm / KS_LINK)[:, None] * t / norm[:, None]

    h_tension = brentq(lambda h: segments(h)[1][:, 0].sum() - span, 1e-9, 1e9, xtol=1e-14,
                       rtol=1e-15)
    t, seg = segments(h_tension)
    x_static = np.concatenate([[[0.0, 0.0]], np.cumsum(seg, axis=0)])
    b = ModelBuilder(dim=2)
    for k in range(n):
        # start from a sag half as deep: every spring stretched, every particle away from rest
        start = [x_static[k, 0], 0.5 * x_static[k, 1]]
        b.add_particle(start, M_ANCHOR if k in (0, n - 1) else M_LINK)
    for k in range(n - 1):
        b.add_spring(k, k + 1, KS_LINK, KD_LINK, REST_LINK)
    b.add_gravity([0.0, -G])
    b.add_drag(DRAG_LINK)
    ctrl = np.zeros((n, 2))
    ctrl[0] = [0.0, M_ANCHOR * G] - t[0]
    ctrl[-1] = [0.0, M_ANCHOR * G] + t[-1]
    return b.finalize(), x_static, ctrl


def settle(model, ctrl, integrator, seconds, h=None):
    system = ParticleSystem(model, integrator=integrator)
    system.control[0] = ctrl
    if h is None:
        substeps = auto_substeps(model, integrator, 0.05)
        system.step(0.05 / substeps, int(round(seconds / 0.05)) * substeps)
    else:
        system.step(h, int(round(seconds / h)))
    assert np.all(np.isfinite(system.x)) and np.all(np.isfinite(system.v))
    return system


@pytest.mark.parametrize("shape", ["vertical", "suspended"])
@pytest.mark.parametrize("n, integrator", [(100, "implicit_euler"), (100, "rk4"),
                                           (100, "verlet"), (1000, "implicit_euler")])
def test_3_long_chain_hangs_at_its_static_solution(shape, n, integrator):
    model, x_static, ctrl = (vertical_chain if shape == "vertical" else suspended_chain)(n)
    if integrator == "implicit_euler":
        # backward Euler's fixed point is the exact equilibrium (f(x) = 0), reached in big steps
        # (h omega_max = 630; but h = 0.5 s, one linearisation per step, does not settle the
        # 1000-particle suspended chain from its half-sag start: see docs/accuracy.md)
        system = settle(model, ctrl, integrator, 100.0, h=0.1)
    else:
        system = settle(model, ctrl, integrator, 8.0)
    x = system.x[0]
    stretch_static = np.linalg.norm(np.diff(x_static, axis=0), axis=1) - REST_LINK
    stretch_now = np.linalg.norm(np.diff(x, axis=0), axis=1) - REST_LINK
    sag_static = -x_static[:, 1].min()
    print(f"{shape} n={n} {integrator}: max stretch {stretch_static.max():.4e} m, "
          f"sag {sag_static:.4f} m, position error {np.abs(x - x_static).max():.2e} m")
    assert stretch_static.max() > 1e-3 * REST_LINK  # the stretch is there to be measured
    np.testing.assert_allclose(stretch_now, stretch_static, rtol=1e-6, atol=1e-12)
    assert -x[:, 1].min() == pytest.approx(sag_static, rel=1e-8)
    assert np.abs(x - x_static).max() < 1e-7


def test_3_thousand_particle_chain_stays_finite_with_auto_substeps():
    model, x_static, ctrl = suspended_chain(1000)
    system = ParticleSystem(model, integrator="semi_implicit_euler")
    system.control[0] = ctrl
    substeps = auto_substeps(model, "semi_implicit_euler", 0.05)
    for _ in range(10):
        system.step(0.05 / substeps, substeps)
        assert np.all(np.isfinite(system.x)) and np.all(np.isfinite(system.v))
    assert np.abs(system.v).max() > 0.01  # it moved (the start is away from rest)


# --- 4. damping extremes -----------------------------------------------------------------------

def damped_exact(t, zeta, omega, u0, du0):
    """(u, u') at t of u'' + 2 zeta omega u' + omega^2 u = 0, for any zeta >= 0."""
    if zeta < 1.0:
        g, wd = zeta * omega, omega * math.sqrt(1.0 - zeta * zeta)
        a, b = u0, (du0 + g * u0) / wd
        e, cs, sn = math.exp(-g * t), math.cos(wd * t), math.sin(wd * t)
        u = e * (a * cs + b * sn)
        return u, -g * u + e * wd * (b * cs - a * sn)
    if zeta == 1.0:
        b = du0 + omega * u0
        e = math.exp(-omega * t)
        return (u0 + b * t) * e, (b - omega * (u0 + b * t)) * e
    s = omega * math.sqrt(zeta * zeta - 1.0)
    l1, l2 = -zeta * omega + s, -zeta * omega - s
    a = (du0 - l2 * u0) / (l1 - l2)
    e1, e2 = math.exp(l1 * t), math.exp(l2 * t)
    return a * e1 + (u0 - a) * e2, l1 * a * e1 + l2 * (u0 - a) * e2


# step sizes that put each method well into its asymptotic range: h omega = z by order
Z_BY_ORDER = {1: 0.002, 2: 0.02, 4: 0.1}


@pytest.mark.parametrize("zeta", [0.0, 1.0, 10.0, 100.0])
@pytest.mark.parametrize("integrator", ALL)
def test_4_damping_extremes_against_the_closed_form(integrator, zeta):
    """u'' + 2 zeta omega u' + omega^2 u = 0, 90 % of the damping from the spring, 10 % from
    drag (the damping every mode is guaranteed, which euler and midpoint need for any stable
    step). The phase-space error at T = 1 s is below (1 + omega T) z^p (leading error constants
    of these methods are <= 1/2 per radian) and falls at the method's order p."""
    ks, m, u0, du0, t_end = 50.0, 0.2, 0.05, 0.3, 1.0
    omega = math.sqrt(2.0 * ks / m)
    c = 2.0 * zeta * omega  # = (2 kd + drag) / m
    model = spring_pair(ks, m, kd=0.45 * c * m, drag=0.1 * c * m, u0=u0, du0=du0)
    try:
        base = auto_substeps(model, integrator, t_end, max_substeps=10**7)
    except ValueError:
        assert integrator in ("euler", "midpoint") and zeta == 0.0  # no stable step undamped
        return
    u_exact, du_exact = damped_exact(t_end, zeta, omega, u0, du0)
    scale = math.hypot(u0, du0 / omega)
    order = INTEGRATORS[integrator].order
    z = Z_BY_ORDER[order]
    n0 = max(base, math.ceil(t_end * omega / z))
    errors = []
    for n in (n0, 2 * n0):
        system = ParticleSystem(model, integrator=integrator)
        system.step(t_end / n, n)
        u, du = stretch(system)
        # phase-space error (u in m, u'/omega in m), relative to the initial amplitude
        errors.append(math.hypot(u - u_exact, (du - du_exact) / omega) / scale)
    print(f"{integrator} zeta={zeta}: n={n0} (auto {base}), relative errors {errors}")
    assert errors[0] < (1.0 + omega * t_end) * (omega * t_end / n0) ** order
    if errors[1] > 1e-11:  # where above round-off, falling at the method's order
        assert math.log2(errors[0] / errors[1]) == pytest.approx(order, abs=0.3)


# --- 5. degenerate springs ---------------------------------------------------------------------

@pytest.mark.parametrize("integrator", ALL)
def test_5_compression_through_zero_length(integrator):
    # particles 0 and 1 fly head-on through each other (spring 0-1 passes through L = 0);
    # particle 2 starts on top of particle 0 (spring 0-2 coincident); three springs in a
    # triangle, so implicit_euler takes its banded (non-chain) solve
    b = ModelBuilder(dim=2)
    b.add_particle([-0.05, 0.0], 0.1, [4.0, 0.0])
    b.add_particle([0.05, 0.0], 0.1, [-4.0, 0.0])
    b.add_particle([-0.05, 0.0], 0.1, [4.0, 0.0])
    b.add_spring(0, 1, stiffness=20.0, damping=0.2, rest_length=0.3)
    b.add_spring(1, 2, stiffness=20.0, damping=0.2, rest_length=0.3)
    b.add_spring(0, 2, stiffness=20.0, damping=0.2, rest_length=0.3)
    system = ParticleSystem(b.finalize(), integrator=integrator)
    crossed = False
    for _ in range(200):
        system.step(1e-3, 1)
        assert np.all(np.isfinite(system.x)) and np.all(np.isfinite(system.v))
        crossed |= system.x[0, 0, 0] > system.x[0, 1, 0]
    assert crossed
    assert np.all(np.isfinite(system.energy()))


@numba.njit
def assemble_from_python(dyn, lanes, h, scratch, dim):
    """``assemble`` (compiled for calls from compiled code only) called from Python."""
    assemble(dyn, lanes, h, scratch, numba.literally(dim))


def implicit_matrix(x, v, h, model):
    """Dense (n d, n d) matrix A and rhs ``physics.implicit.assemble`` builds (chain storage)."""
    n, d = x.shape
    work, _ = new_work(1, n, d, "implicit_euler", model.spring_ij)
    one = Lanes(x.reshape(n, d, 1).copy(), v.reshape(n, d, 1).copy(), np.zeros((n, d, 1)),
                np.zeros(1), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64),
                np.zeros(1, dtype=np.int64))
    scratch = work.block_scratch(0)
    assemble_from_python(Dynamics.of(model), one, float(h), scratch, d)
    imp = scratch.implicit
    a = np.zeros((n * d, n * d))
    for i in range(n):
        a[i * d:(i + 1) * d, i * d:(i + 1) * d] = imp.diag[:, i]
        if i + 1 < n:
            off = imp.off[:, i]
            a[i * d:(i + 1) * d, (i + 1) * d:(i + 2) * d] = off
            a[(i + 1) * d:(i + 2) * d, i * d:(i + 1) * d] = off.T
    return a, imp.rhs.copy()


@pytest.mark.parametrize("length", [0.0, 1e-13, 1e-9, 1e-3, 0.2, 5.0])
def test_5_spring_jacobian_is_finite_and_the_matrix_positive_definite(length):
    # coincident (0), below SPRING_MIN_LENGTH (1e-13), deep compression (1e-9, 1e-3 against a
    # rest length of 1), and stretched (5): the clamped Jacobian keeps A symmetric positive
    # definite with finite entries
    b = ModelBuilder(dim=3)
    b.add_particle([0.0, 0.0, 0.0], 0.1)
    b.add_particle([length, 0.0, 0.0], 0.2)
    b.add_particle([length, 1.0, 0.5], 0.3)
    b.add_spring(0, 1, stiffness=1e4, damping=2.0, rest_length=1.0)
    b.add_spring(1, 2, stiffness=1e4, damping=2.0, rest_length=1.0)
    model = b.finalize()
    x = model.initial_position.copy()
    v = np.array([[0.3, -0.2, 0.1], [-1.0, 0.5, 0.0], [0.0, 0.0, 2.0]])
    a, rhs = implicit_matrix(x, v, 0.1, model)
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(rhs))
    np.testing.assert_allclose(a, a.T, rtol=0, atol=1e-9 * np.abs(a).max())
    assert np.linalg.eigvalsh(a).min() >= 0.1 - 1e-9  # >= the smallest mass
    system = ParticleSystem(model, integrator="implicit_euler")
    system.v[0] = v
    system.step(0.1, 50)
    assert np.all(np.isfinite(system.x)) and np.all(np.isfinite(system.v))


# --- 6. energy over 1e5 steps ------------------------------------------------------------------

Z6, STEPS6 = 0.1, 100_000


def energy_history(integrator, z=Z6, steps=STEPS6, every=10):
    ks, m = 50.0, 0.2
    omega = math.sqrt(2.0 * ks / m)
    system = ParticleSystem(spring_pair(ks, m, u0=0.1, du0=0.0), integrator=integrator)
    e = [oscillator_energy(system)]
    for _ in range(steps // every):
        system.step(z / omega, every)
        e.append(oscillator_energy(system))
    return np.array(e)


@pytest.mark.parametrize("integrator, bound", [
    # semi-implicit Euler conserves Q = v^2 + w^2 x^2 - h w^2 x v exactly; starting at v = 0,
    # Q = 2 E0 and E = E0 + h w^2 x v / 2 with |h w^2 x v / 2| <= (z/2) E, so
    # |E/E0 - 1| <= (z/2)/(1 - z/2)
    ("semi_implicit_euler", (Z6 / 2.0) / (1.0 - Z6 / 2.0)),
    # velocity Verlet conserves v^2 + (1 - z^2/4) w^2 x^2; from v = 0: E/E0 in [1 - z^2/4, 1]
    ("verlet", Z6 ** 2 / 4.0),
])
def test_6_symplectic_energy_error_stays_bounded(integrator, bound):
    e = energy_history(integrator)
    rel = np.abs(e / e[0] - 1.0)
    print(f"{integrator}: max |E/E0 - 1| over {STEPS6} steps {rel.max():.3e} (bound {bound:.3e})")
    assert rel.max() <= bound * (1.0 + 1e-6)
    assert rel.max() >= 0.5 * bound  # the oscillation really reaches that size: a tight bound
    # no drift: the last tenth oscillates exactly like the first
    tenth = len(rel) // 10
    assert rel[-tenth:].max() == pytest.approx(rel[:tenth].max(), rel=1e-3)


@pytest.mark.parametrize("integrator", ["rk4", "implicit_euler"])
def test_6_dissipative_energy_loss_matches_its_closed_form(integrator):
    # RK4: |R(iz)|^2 = 1 - z^6/72 + z^8/576; backward Euler: 1/(1 + z^2), per step
    z = Z6
    factor = (1.0 - z ** 6 / 72.0 + z ** 8 / 576.0) if integrator == "rk4" else 1.0 / (1.0 + z * z)
    e = energy_history(integrator)  # every 10 steps
    loss = 1.0 - e[-1] / e[0]
    print(f"{integrator}: energy lost over {STEPS6} steps at h omega = {z}: {loss:.6e} "
          f"(closed form {1.0 - factor ** STEPS6:.6e})")
    # the whole history, wherever the energy left is above 1e-8 E0 (implicit Euler has lost
    # all but e^-995 of it by the end)
    expected = factor ** (10.0 * np.arange(len(e)))
    keep = expected > 1e-8
    assert keep.sum() > 100
    np.testing.assert_allclose(e[keep] / e[0], expected[keep], rtol=1e-6)


def test_6_nonlinear_chain_energy_error_does_not_drift():
    """A 2-D chain swinging from a floating anchor (geometric nonlinearity, gravity, chaotic):
    the symplectic methods' energy error over 1e5 steps does not grow (the second half of the run
    is no worse than the first) and scales as h^p. The anchor (1e12 kg, its weight cancelled by a
    control force) is left out of the energy: it does not move measurably, but its m g y would
    swamp the rest."""
    b = ModelBuilder(dim=2)
    for i in range(6):
        b.add_particle([0.15 * i, 0.0], 0.1 if i else 1e12)
    for i in range(5):
        b.add_spring(i, i + 1, stiffness=200.0, rest_length=0.15)
    b.add_gravity([0.0, -9.81])
    model = b.finalize()
    omega = frequency_bounds(model).omega_max

    def chain_energy(system):
        x, v = system.x[0, 1:], system.v[0, 1:]
        lengths = np.linalg.norm(np.diff(system.x[0], axis=0), axis=1)
        return float(0.5 * 0.1 * (v ** 2).sum() + 0.1 * 9.81 * x[:, 1].sum()
                     + 0.5 * 200.0 * ((lengths - 0.15) ** 2).sum())

    scale = 0.1 * 9.81 * 0.15 * (1 + 2 + 3 + 4 + 5)  # the potential energy the swing exchanges
    for integrator in ("semi_implicit_euler", "verlet"):
        worst = {}
        for refine in (1, 2):  # the same 1e5 / omega_max * 0.1 seconds at h and h/2
            system = ParticleSystem(model, integrator=integrator)
            system.control[0, 0, 1] = 1e12 * 9.81  # the anchor floats
            e0 = chain_energy(system)
            errors = []
            for _ in range(1000):
                system.step(0.1 / omega / refine, 100 * refine)
                errors.append(abs(chain_energy(system) - e0) / scale)
            tenths = np.array(errors).reshape(10, 100).max(axis=1)
            print(f"{integrator} h/{refine}: max relative energy error per tenth of the run "
                  f"{np.array2string(tenths, precision=2)}")
            # no drift: the second half of the run no worse than the first
            assert tenths[5:].max() <= 1.5 * tenths[:5].max()
            worst[refine] = tenths.max()
        # and the bound is the method's: it falls as h^p
        order = INTEGRATORS[integrator].order
        assert 2.0 ** order / 1.6 <= worst[1] / worst[2] <= 2.0 ** order * 1.6


# --- 7. free fall and projectile with drag ------------------------------------------------------

@pytest.mark.parametrize("integrator", ["verlet", "midpoint", "rk4"])
def test_7_free_fall_is_exact(integrator):
    x0, v0, g = np.array([0.3, 2.0, -1.0]), np.array([1.5, 4.0, 0.5]), np.array([0.0, -9.81, 0.0])
    b = ModelBuilder(dim=3)
    b.add_particle(x0, 0.7, v0)
    b.add_gravity(g)
    system = ParticleSystem(b.finalize(), integrator=integrator)
    t = 1.37
    system.step(t / 7, 7)  # the quadratic x(t) is integrated exactly at any h
    np.testing.assert_allclose(system.x[0, 0], x0 + v0 * t + 0.5 * g * t * t, rtol=1e-14,
                               atol=1e-14)
    np.testing.assert_allclose(system.v[0, 0], v0 + g * t, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("integrator", ALL)
def test_7_projectile_with_drag_matches_its_closed_form(integrator):
    m, k, g = 0.5, 0.8, np.array([0.0, -9.81])
    x0, v0 = np.array([0.0, 1.0]), np.array([4.0, 6.0])
    b = ModelBuilder(dim=2)
    b.add_particle(x0, m, v0)
    b.add_gravity(g)
    b.add_drag(k)
    model = b.finalize()
    t = 2.0
    v_inf = m * g / k  # v(t) = v_inf + (v0 - v_inf) e^{-k t/m}
    x_exact = x0 + v_inf * t + (v0 - v_inf) * (m / k) * (1.0 - math.exp(-k * t / m))
    order = INTEGRATORS[integrator].order
    n0 = {1: 2000, 2: 200, 4: 25}[order]
    errors = []
    for n in (n0, 2 * n0, 4 * n0):
        system = ParticleSystem(model, integrator=integrator)
        system.step(t / n, n)
        errors.append(np.abs(system.x[0, 0] - x_exact).max())
    measured = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print(f"{integrator}: errors {errors}, orders {measured}")
    # converging to the closed form at the method's order (errors 1e-2 .. 1e-9 m, far above
    # round-off)
    np.testing.assert_allclose(measured, order, atol=0.15)


# --- 8. collisions ------------------------------------------------------------------------------

def apex_heights(integrator, h, kr=0.8, h0=1.0, bounces=4):
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, h0], 1.0)
    b.add_gravity([0.0, -9.81])
    b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=kr)
    system = ParticleSystem(b.finalize(), integrator=integrator)
    apexes, vy_before = [], 0.0
    while len(apexes) < bounces:
        system.step(h, 1)
        vy = system.v[0, 0, 1]
        if vy_before > 0.0 >= vy:
            apexes.append(system.x[0, 0, 1])
        vy_before = vy
        assert system.t[0] < 10.0
    return np.array(apexes)


@pytest.mark.parametrize("integrator", ALL)
def test_8_bounce_apex_heights_within_order_h(integrator):
    """Apex n is k_r^(2n) h0 up to O(h). Each bounce adds a relative error of at most
    C g h / v (v the impact speed): the flight down and up (each <= g h/v for a first-order
    method: its position is off by <= g h t / 2 after a flight of t = v/g) and the impact (the
    wall is found at the end of a substep: the speed used is off by <= g h, 2 g h/v in energy),
    C = 4 / k_r covering the slower rise after the impact. The errors accumulate."""
    kr, h0, g = 0.8, 1.0, 9.81
    n = np.arange(1, 5)
    expected = kr ** (2 * n) * h0
    speeds = kr ** (n - 1) * math.sqrt(2.0 * g * h0)  # impact speed before bounce n
    errors = {}
    for h in (1e-3, 2.5e-4, 6.25e-5):
        rel = np.abs(apex_heights(integrator, h, kr, h0) / expected - 1.0)
        bound = np.cumsum(4.0 / kr * g * h / speeds)
        print(f"{integrator} h={h}: relative apex errors {rel} (bound {bound})")
        assert np.all(rel <= bound)
        errors[h] = rel.max()
    assert errors[6.25e-5] < errors[1e-3] / 4.0  # falls with h (16x smaller h)


def triangle_model():
    """Six linked particles inside an equilateral triangle (walls meeting at 60 degrees)."""
    b = ModelBuilder(dim=2)
    for i in range(6):
        b.add_particle([0.2 * i - 0.5, 0.0], mass=0.1)
    for i in range(5):
        b.add_spring(i, i + 1, stiffness=50.0, damping=0.1)
    for k in range(3):
        angle = np.pi / 2 + k * 2 * np.pi / 3
        n = -np.array([np.cos(angle), np.sin(angle)])  # inward
        b.add_wall(-n, n, restitution=0.8)
    return b.finalize()


def box_model(dim):
    b = ModelBuilder(dim=dim)
    for i in range(6):
        x = np.zeros(dim)
        x[0] = 0.2 * i
        x[1] = 1.0
        b.add_particle(x, mass=0.1 + 0.05 * i)
    for i in range(5):
        b.add_spring(i, i + 1, stiffness=80.0, damping=0.2)
    b.add_spring(0, 2, stiffness=30.0, damping=0.1, rest_length=0.4)  # not a chain
    g = np.zeros(dim)
    g[1] = -9.81
    b.add_gravity(g)
    lo = np.full(dim, -1.0)
    lo[1] = 0.0
    b.add_box(lo, np.full(dim, 2.0), restitution=0.7)
    return b.finalize()


def wall_depths(system):
    m = system.model
    return (np.einsum("enk,wk->enw", system.x, m.wall_normal)
            - np.einsum("wk,wk->w", m.wall_point, m.wall_normal)[None, None])


@pytest.mark.parametrize("integrator", ALL)
@pytest.mark.parametrize("scene", ["box2", "box3", "triangle"])
def test_8_no_particle_behind_a_wall_after_any_step(rng, integrator, scene):
    model = {"box2": lambda: box_model(2), "box3": lambda: box_model(3),
             "triangle": triangle_model}[scene]()
    system = ParticleSystem(model, num_envs=8, integrator=integrator)
    # 1..1000 m/s: at h = 5 ms the fastest travel 5 m per substep, more than the box
    speed = 10.0 ** rng.uniform(0.0, 3.0, (8, 6, 1))
    system.v[:] = speed * rng.normal(size=system.v.shape) / math.sqrt(model.dim)
    far = 0.0
    for _ in range(100):
        far = max(far, float(np.abs(system.v).max()) * 5e-3)
        system.step(5e-3, 1)
        assert np.all(np.isfinite(system.x)) and np.all(np.isfinite(system.v))
        assert wall_depths(system).min() >= -1e-12
    assert far > 3.0  # v h exceeded the box size


@pytest.mark.parametrize("start", ["lying", "dropped"])
@pytest.mark.parametrize("integrator", ALL)
def test_8_chain_on_the_floor_comes_to_rest_without_jitter_or_sinking(rng, integrator, start):
    b = ModelBuilder(dim=2)
    for i in range(6):
        # lying on the floor (or dropped from up to 2 cm), springs off their rest length by up
        # to 3 cm, small random velocities
        y = rng.uniform(0.0, 0.02) if start == "dropped" else 0.0
        b.add_particle([0.2 * i + rng.uniform(-0.03, 0.03), y], 0.1, rng.normal(0.0, 0.05, 2))
    for i in range(5):
        b.add_spring(i, i + 1, stiffness=100.0, damping=0.5, rest_length=0.2)
    b.add_gravity([0.0, -9.81])
    b.add_drag(0.05)
    b.add_box([-1.0, 0.0], [2.0, 2.0], restitution=0.8)
    model = b.finalize()
    # 5 substeps per 50 ms action (the envs default to 3), or more if the integrator needs them
    substeps = max(5, auto_substeps(model, integrator, 0.05))
    h = 0.05 / substeps
    system = ParticleSystem(model, integrator=integrator)
    for _ in range(60):  # 3 s to settle
        system.step(h, substeps)
    heights, vy = [], []
    for _ in range(20):  # then 1 s more, watched every action
        system.step(h, substeps)
        heights.append(system.x[0, :, 1].copy())
        vy.append(system.v[0, :, 1].copy())
    heights, vy = np.array(heights), np.array(vy)
    print(f"{integrator} ({substeps} substeps): heights in [{heights.min():.2e}, "
          f"{heights.max():.2e}] m, max |v_y| {np.abs(vy).max():.2e} m/s")
    assert heights.min() >= 0.0  # no sinking
    # held on the floor (every integrator, explicit Euler too: its particles are held from the
    # slow arrival on, so its lagging position no longer makes them hop)
    assert heights.max() < 1e-12  # lying on the floor ...
    assert np.abs(vy).max() < 1e-12  # ... still
    assert system.impacts[0] == 0 and system.contacts[0] == 6 * substeps  # resting contacts


@pytest.mark.parametrize("integrator", ALL)
def test_8_kinetic_energy_after_an_impact(integrator):
    """V' = V_T - k_r V_N: the normal part of the kinetic energy is scaled by exactly k_r^2, the
    tangential part kept; for a head-on impact the whole kinetic energy is k_r^2 times before."""
    kr, m = 0.6, 0.4
    for tangential in (0.0, 3.0):
        b = ModelBuilder(dim=2)
        b.add_particle([0.0, 0.012], m, [tangential, -5.0])
        b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=kr)
        system = ParticleSystem(b.finalize(), integrator=integrator)
        ke_before = float(system.energy()[0, 0])
        system.step(1e-3, 5)  # one impact, no forces
        assert system.contacts[0] == 1
        ke_after = float(system.energy()[0, 0])
        assert 0.5 * m * system.v[0, 0, 1] ** 2 == pytest.approx(kr ** 2 * 0.5 * m * 25.0,
                                                                 rel=1e-12)
        assert system.v[0, 0, 0] == tangential
        assert ke_after <= ke_before
        if tangential == 0.0:
            assert ke_after == pytest.approx(kr ** 2 * ke_before, rel=1e-12)


# --- 9. through the env -------------------------------------------------------------------------

@pytest.mark.parametrize("integrator", ALL)
def test_9_every_integrator_through_the_env_on_the_stiff_scene(integrator):
    import gymnasium as gym

    import particle_gym  # noqa: F401  (registers the ids)

    kwargs = dict(spring_stiffness=1e5, integrator=integrator, substeps="auto")
    if integrator == "euler":
        # 7.8e5 substeps per action would be needed (drag alone damps the stiff modes): auto
        # refuses rather than return an unstable or absurd count
        with pytest.raises(ValueError, match="max_substeps"):
            gym.make("particle_gym/ChainReach-v0", **kwargs)
        return
    env = gym.make("particle_gym/ChainReach-v0", **kwargs)
    obs, info = env.reset(seed=0)
    assert int(np.asarray(info["substeps"]).ravel()[0]) >= 1
    env.action_space.seed(0)
    # midpoint's stability rests on drag alone: 1997 substeps per action here, 45 s for 1e4
    # steps on the 2-core test machine; 2e3 steps (4e6 substeps) show the same (an unstable
    # mode would blow up within hundreds of substeps) inside the battery's time budget
    steps = 2_000 if integrator == "midpoint" else 10_000
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.all(np.isfinite(obs))
        assert not info["diverged"]
        if terminated or truncated:
            obs, info = env.reset()
    env.close()
