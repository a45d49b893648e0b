"""Forces and one substep of every integrator, compiled kernels against an independent oracle.

The oracle below is plain Python/numpy written from the handout's formulas; it reads the scene
description (a dict of the builder's inputs), never the kernels or the Model arrays. Also:
spring forces are equal and opposite (total momentum conserved over many steps), and coincident
spring endpoints give no NaN.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem

TOL = dict(rtol=1e-12, atol=1e-12)
# the methods the oracle below implements (implicit_euler's linear solve is not re-derived here)
INTEGRATOR_NAMES = ["euler", "semi_implicit_euler", "midpoint", "rk4", "verlet"]


# --- a random scene with every force type and tilted walls -----------------------------------

def random_scene(rng: np.random.Generator, dim: int, num_particles: int = 6) -> dict:
    """Plain description of a scene: the builder's inputs, in Python lists and floats."""
    n = num_particles
    x = rng.uniform(-1.0, 1.0, (n, dim))
    pairs = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (0, 3), (5, 1), (2, 5)]  # not only neighbours
    springs = [(i, j, float(rng.uniform(10.0, 100.0)), float(rng.uniform(0.0, 1.0)),
                float(rng.uniform(0.5, 1.5) * np.linalg.norm(x[i] - x[j])))
               for i, j in pairs if i < n and j < n]
    v = rng.normal(0.0, 1.0, (n, dim))
    walls = []
    for k in range(3):
        # every particle in front of the wall; the nearest one 4 mm (k = 0: it crosses within
        # the first 10 ms substep), 2 cm (k = 1: later) and 30 cm (k = 2: not at all) away and
        # heading for it at about 3 m/s
        normal = rng.normal(size=dim)  # not unit: the builder normalises it
        unit = normal / np.linalg.norm(normal)
        nearest = int(np.argmin(x @ unit))
        v[nearest] = 3.0 * (-unit + rng.normal(0.0, 0.2, dim))
        offset = [0.004, 0.02, 0.3][k]
        walls.append((list(x[nearest] - offset * unit), list(normal),
                      float(rng.uniform(0.0, 1.0))))
    return dict(
        dim=dim,
        mass=list(rng.uniform(0.1, 2.0, n)),
        x=x.tolist(),
        v=v.tolist(),
        ctrl=rng.normal(0.0, 0.5, (n, dim)).tolist(),
        gravity=[list(rng.normal(0.0, 5.0, dim)), list(rng.normal(0.0, 1.0, dim))],
        drag=[0.3, 0.05],
        springs=springs,  # (i, j, ks, kd, rest)
        attractors=[(list(rng.uniform(-1, 1, dim)), 0.7, 0.2),
                    (list(rng.uniform(-1, 1, dim)), -0.4, 0.1)],  # (centre, strength, softening)
        winds=[(list(rng.normal(size=dim)), list(rng.normal(size=dim)), 1.3, 0.4),
               (list(rng.normal(size=dim)), list(rng.normal(size=dim)), 0.0, -1.0)],
        walls=walls,  # (point, normal, restitution)
    )


def build(scene: dict, walls: bool = True):
    b = ModelBuilder(dim=scene["dim"])
    for m, x, v in zip(scene["mass"], scene["x"], scene["v"], strict=True):
        b.add_particle(x, mass=m, velocity=v)
    for i, j, ks, kd, rest in scene["springs"]:
        b.add_spring(i, j, stiffness=ks, damping=kd, rest_length=rest)
    for g in scene["gravity"]:
        b.add_gravity(g)
    for k in scene["drag"]:
        b.add_drag(k)
    for c, s, e in scene["attractors"]:
        b.add_attractor(c, strength=s, softening=e)
    for base, amp, freq, phase in scene["winds"]:
        b.add_wind(base, amp, frequency=freq, phase=phase)
    if walls:
        for p, normal, kr in scene["walls"]:
            b.add_wall(p, normal, restitution=kr)
    return b.finalize()


# --- the oracle ------------------------------------------------------------------------------

def oracle_forces(scene: dict, x, v, t: float, ctrl) -> np.ndarray:
    """Force accumulators (n, d) N, one force object at a time as in the handout's derivEval."""
    n = len(scene["mass"])
    f = [np.array(ctrl[i], dtype=float) for i in range(n)]  # control: the actuator input
    for i in range(n):
        m = scene["mass"][i]
        for g in scene["gravity"]:
            f[i] += m * np.array(g)  # f = m G
        for k in scene["drag"]:
            f[i] += -k * np.array(v[i])  # f = -k_drag v
        for c, s, e in scene["attractors"]:
            r = np.array(x[i]) - np.array(c)
            f[i] += -s * m * r / (r @ r + e * e) ** 1.5
        for base, amp, freq, phase in scene["winds"]:
            f[i] += np.array(base) + np.array(amp) * math.sin(2.0 * math.pi * freq * t + phase)
    for a, b, ks, kd, rest in scene["springs"]:
        dx = np.array(x[a]) - np.array(x[b])  # Vx = x_a - x_b
        dv = np.array(v[a]) - np.array(v[b])  # Vv = v_a - v_b
        length = math.sqrt(dx @ dx)
        if length < 1e-12:
            continue  # direction undefined: the spring adds nothing (documented in physics.forces)
        # f_a = -[ks (|Vx| - r) + kd (Vv . Vx)/|Vx|] Vx/|Vx|,  f_b = -f_a
        f_a = -(ks * (length - rest) + kd * (dv @ dx) / length) * dx / length
        f[a] += f_a
        f[b] -= f_a
    return np.array(f)


def oracle_accel(scene, x, v, t, ctrl, held=()):
    """f/m, then the contact force of each held (particle, wall): a <- a - min(a . N, 0) N."""
    a = oracle_forces(scene, x, v, t, ctrl) / np.array(scene["mass"])[:, None]
    for i, w in held:
        unit = unit_normal(scene, w)
        a[i] -= min(a[i] @ unit, 0.0) * unit
    return a


def unit_normal(scene, w):
    normal = np.array(scene["walls"][w][1])
    return normal / np.linalg.norm(normal)


def depth(scene, x, i, w):
    """(X_i - P_w) . N_w, m."""
    return (np.array(x[i]) - np.array(scene["walls"][w][0])) @ unit_normal(scene, w)


def free_step(scene, method, x, v, t, ctrl, h, held):
    """One substep of ``method`` from its textbook definition on y = [x, v], walls' holds
    included in the accelerations."""
    acc = lambda x_, v_, t_: oracle_accel(scene, x_, v_, t_, ctrl, held)  # noqa: E731
    if method == "euler":  # y <- y + h f(y)
        return x + h * v, v + h * acc(x, v, t)
    if method == "semi_implicit_euler":  # v <- v + h a(x, v); x <- x + h v_new
        v1 = v + h * acc(x, v, t)
        return x + h * v1, v1
    if method == "midpoint":  # y <- y + h f(y + h/2 f(y))
        xm, vm = x + 0.5 * h * v, v + 0.5 * h * acc(x, v, t)
        return x + h * vm, v + h * acc(xm, vm, t + 0.5 * h)
    if method == "rk4":  # y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4)
        k1x, k1v = v, acc(x, v, t)
        k2x, k2v = v + 0.5 * h * k1v, acc(x + 0.5 * h * k1x, v + 0.5 * h * k1v, t + 0.5 * h)
        k3x, k3v = v + 0.5 * h * k2v, acc(x + 0.5 * h * k2x, v + 0.5 * h * k2v, t + 0.5 * h)
        k4x, k4v = v + h * k3v, acc(x + h * k3x, v + h * k3v, t + h)
        return (x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
                v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v))
    if method == "verlet":
        # velocity Verlet: x1 = x + h v + h^2/2 a0, v1 = v + h/2 (a0 + a1); the velocity-dependent
        # forces in a1 see the Euler-predicted v + h a0 (documented in physics.integrators.verlet)
        a0 = acc(x, v, t)
        x1 = x + h * v + 0.5 * h * h * a0
        return x1, v + 0.5 * h * (a0 + acc(x1, v + h * a0, t + h))
    raise AssertionError(method)


def oracle_substep(scene, method, x, v, t, ctrl, h, rest_speed=0.1):
    """One substep with the walls' contact model, from its definition: step; if a particle
    ends behind a wall, find the earliest time s at which one meets its wall (the root of its
    depth along the method's step from the restart, by brentq to round-off), restart there
    after the handout's response V' = V_T - k_r V_N (or V' = V_T, held on the plane, if it
    arrives at most ``rest_speed`` fast). Returns (x, v, impacts)."""
    pairs = [(i, w) for i in range(x.shape[0]) for w in range(len(scene["walls"]))]
    impacts = 0
    left = h
    while True:
        held = [(i, w) for i, w in pairs
                if depth(scene, x, i, w) <= 1e-12 and v[i] @ unit_normal(scene, w) <= 1e-9]
        x1, v1 = free_step(scene, method, x, v, t, ctrl, left, held)
        crossing = [(i, w) for i, w in pairs if depth(scene, x1, i, w) < -1e-12]
        if not crossing:
            return x1, v1, impacts
        def depth_after(s, i, w, x=x, v=v, t=t, held=held):
            return depth(scene, free_step(scene, method, x, v, t, ctrl, s, held)[0], i, w)

        times = {(i, w): brentq(depth_after, 0.0, left, args=(i, w), xtol=1e-18, rtol=1e-15)
                 for i, w in crossing}
        (i, w), s = min(times.items(), key=lambda item: item[1])
        x, v = free_step(scene, method, x, v, t, ctrl, s, held)
        x, v = x.copy(), v.copy()
        unit = unit_normal(scene, w)
        x[i] -= depth(scene, x, i, w) * unit  # exactly on the plane
        vn = v[i] @ unit
        kr = scene["walls"][w][2]
        if -vn > rest_speed:
            v[i] -= (1.0 + kr) * vn * unit
            impacts += 1
        else:
            v[i] -= vn * unit
        t, left = t + s, left - s


# --- kernels against the oracle --------------------------------------------------------------

@pytest.mark.parametrize("dim", [2, 3])
def test_forces_equal_oracle(rng, dim):
    scene = random_scene(rng, dim)
    system = ParticleSystem(build(scene), num_envs=1)
    system.control[0] = np.array(scene["ctrl"])
    for t in (0.0, 0.37, 2.9):
        x = np.array(scene["x"]) + rng.normal(0.0, 0.1, (6, dim))
        v = np.array(scene["v"]) + rng.normal(0.0, 1.0, (6, dim))
        # each call starts from cleared accumulators: the same buffer, a new state every time
        f = system.forces(x[None], v[None], np.array([t]))[0]
        expected = oracle_forces(scene, x, v, t, np.array(scene["ctrl"]))
        np.testing.assert_allclose(f, expected, **TOL)
        dydt = system.deriv_eval(np.concatenate([x.ravel(), v.ravel()]), t)
        np.testing.assert_allclose(dydt[6 * dim:].reshape(6, dim),
                                   expected / np.array(scene["mass"])[:, None], **TOL)
    # each force type contributes (else the comparison above proves less than it seems)
    assert np.abs(expected).min() > 1e-3


@pytest.mark.parametrize("dim", [2, 3])
def test_deriv_eval_equals_oracle(rng, dim):
    scene = random_scene(rng, dim)
    system = ParticleSystem(build(scene), num_envs=2)
    system.control[:] = np.array(scene["ctrl"])
    y = system.get_state() + rng.normal(0.0, 0.1, (2, system.dim))
    dydt = system.deriv_eval(y, 0.8)
    half = system.dim // 2
    for e in range(2):
        x, v = y[e, :half].reshape(6, dim), y[e, half:].reshape(6, dim)
        a = oracle_accel(scene, x, v, 0.8, np.array(scene["ctrl"]))
        np.testing.assert_allclose(dydt[e], np.concatenate([v.ravel(), a.ravel()]), **TOL)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("method", INTEGRATOR_NAMES)
def test_one_substep_with_collisions_equals_oracle(rng, method, dim):
    scene = random_scene(rng, dim)
    system = ParticleSystem(build(scene), num_envs=1, integrator=method)
    system.control[:] = np.array(scene["ctrl"])
    t0, h = 0.6, 0.01
    system.t[:] = t0
    x0, v0 = system.x[0].copy(), system.v[0].copy()
    system.step(h, 1)
    x1, v1, impacts = oracle_substep(scene, method, x0, v0, t0, np.array(scene["ctrl"]), h)
    assert impacts >= 1  # the scene is built so that a wall acts in this substep
    np.testing.assert_allclose(system.x[0], x1, **TOL)
    np.testing.assert_allclose(system.v[0], v1, **TOL)
    assert system.impacts[0] == impacts
    assert system.t[0] == pytest.approx(t0 + h, abs=1e-15)


# --- spring forces are equal and opposite ----------------------------------------------------

def random_spring_graph(rng, num_particles=8, num_springs=14, dim=3):
    b = ModelBuilder(dim=dim)
    x = rng.uniform(0.0, 1.0, (num_particles, dim))
    mass = rng.uniform(0.1, 2.0, num_particles)
    v = rng.normal(0.0, 1.0, (num_particles, dim))
    for i in range(num_particles):
        b.add_particle(x[i], mass=mass[i], velocity=v[i])
    pairs = set()
    while len(pairs) < num_springs:
        i, j = sorted(rng.choice(num_particles, size=2, replace=False))
        pairs.add((int(i), int(j)))
    for i, j in sorted(pairs):
        b.add_spring(i, j, stiffness=rng.uniform(10.0, 100.0), damping=rng.uniform(0.0, 1.0),
                     rest_length=rng.uniform(0.5, 1.5) * np.linalg.norm(x[i] - x[j]))
    return b.finalize(), sorted(pairs)


@pytest.mark.parametrize("method", list(INTEGRATORS))
def test_total_momentum_is_conserved(rng, method):
    model, pairs = random_spring_graph(rng)
    assert any(j - i > 1 for i, j in pairs)  # springs between non-neighbours too
    system = ParticleSystem(model, num_envs=1, integrator=method)
    m = model.particle_mass[:, None]
    p0 = (m * system.v[0]).sum(axis=0)
    # round-off scale: each substep rounds every m v to ~1 ulp, so the drift is a random walk of
    # about eps * sum m |v| per substep (measured ~2e-14 here, against a bound ~1e-12)
    scale = float((m * np.abs(system.v[0])).sum())
    v_start = system.v[0].copy()
    drift = 0.0
    for _ in range(40):
        system.step(1e-3, 50)  # 2000 substeps in all
        p = (m * system.v[0]).sum(axis=0)
        drift = max(drift, float(np.abs(p - p0).max()))
        assert np.all(np.isfinite(system.x))
    print(f"{method}: momentum drift {drift:.2e} (scale {scale:.2f})")
    assert drift <= 4.0 * np.finfo(float).eps * scale * 2000 ** 0.5
    # the springs did act: single particles' velocities changed by O(1)
    assert np.abs(system.v[0] - v_start).max() > 0.1


# --- coincident spring endpoints -------------------------------------------------------------

@pytest.mark.parametrize("method", list(INTEGRATORS))
@pytest.mark.parametrize("relative_velocity", [0.0, 0.5])
def test_coincident_spring_endpoints_give_no_nan(method, relative_velocity):
    b = ModelBuilder(dim=3)
    b.add_particle([0.0, 1.0, 0.0], mass=0.2)
    b.add_particle([0.3, 1.0, 0.0], mass=0.2, velocity=[relative_velocity, 0.0, 0.0])
    b.add_particle([0.3, 1.0, 0.0], mass=0.2)  # on top of particle 1
    b.add_spring(0, 1, stiffness=50.0, damping=0.3)
    b.add_spring(1, 2, stiffness=50.0, damping=0.3, rest_length=0.2)
    b.add_gravity([0.0, -9.81, 0.0])
    b.add_box([-2.0, 0.0, -2.0], [2.0, 3.0, 2.0], restitution=0.5)
    system = ParticleSystem(b.finalize(), num_envs=1, integrator=method)
    dydt = system.deriv_eval()
    assert np.all(np.isfinite(dydt))
    if relative_velocity == 0.0:
        # coincident and comoving: spring 1-2 adds nothing, particle 2 feels gravity alone
        np.testing.assert_array_equal(dydt[0, -3:], [0.0, -9.81, 0.0])
    for _ in range(20):
        system.step(1e-3, 10)
        assert np.all(np.isfinite(system.x)) and np.all(np.isfinite(system.v))
        assert system.healthy[0]
    assert np.all(np.isfinite(system.energy()))
