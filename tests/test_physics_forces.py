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
    walls = []
    for k in range(3):
        normal = rng.normal(size=dim)  # not unit: the builder normalises it
        unit = normal / np.linalg.norm(normal)
        # through particle k, offset so it is just behind (k = 0), inside eps (k = 1) or clear
        offset = [0.004, -0.01, -0.3][k]
        walls.append((list(x[k] + offset * unit), list(normal), float(rng.uniform(0.0, 1.0))))
    return dict(
        dim=dim,
        mass=list(rng.uniform(0.1, 2.0, n)),
        x=x.tolist(),
        v=rng.normal(0.0, 1.0, (n, dim)).tolist(),
        ctrl=rng.normal(0.0, 0.5, (n, dim)).tolist(),
        gravity=[list(rng.normal(0.0, 5.0, dim)), list(rng.normal(0.0, 1.0, dim))],
        drag=[0.3, 0.05],
        springs=springs,  # (i, j, ks, kd, rest)
        attractors=[(list(rng.uniform(-1, 1, dim)), 0.7, 0.2),
                    (list(rng.uniform(-1, 1, dim)), -0.4, 0.1)],  # (centre, strength, softening)
        winds=[(list(rng.normal(size=dim)), list(rng.normal(size=dim)), 1.3, 0.4),
               (list(rng.normal(size=dim)), list(rng.normal(size=dim)), 0.0, -1.0)],
        walls=walls,  # (point, normal, restitution)
        eps=0.02,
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
        b.set_contact_epsilon(scene["eps"])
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


def oracle_accel(scene, x, v, t, ctrl):
    return oracle_forces(scene, x, v, t, ctrl) / np.array(scene["mass"])[:, None]


def oracle_collide(scene, x, v, v_start, h):
    """Collisions at the end of a substep of ``h`` s, particle by particle (they are
    independent), walls in the order they were added; ``v_start`` is the velocity at the start
    of the substep.

    Handout detection and response V' = V_T - k_r V_N, with the two refinements documented in
    ``physics.collisions.collide``: V_N is the normal speed at the wall,
    |V_N,wall|^2 = V_N^2 - 2 a_N D for a particle found a depth D behind it
    (a_N = N.(V - V_start)/h), and resting contact (k_r = 0) when that is <= 0 or the inbound
    speed is at most 3 times what the substep added.
    Then, for walls meeting at less than 90 degrees, passes over the walls repeat until the
    particle is behind none (by more than 1e-12 m)."""
    x, v = x.copy(), v.copy()
    contacts = 0
    walls = [(np.array(p), np.array(nr) / np.linalg.norm(nr), kr) for p, nr, kr in scene["walls"]]
    for i in range(x.shape[0]):
        for p, nrm, kr in walls:
            depth = (x[i] - p) @ nrm
            if depth < scene["eps"] and nrm @ v[i] < 0.0:  # within eps and heading in
                vn = nrm @ v[i]
                v_t = v[i] - vn * nrm  # V_T = V - V_N
                dvn = nrm @ (v[i] - v_start[i])  # a_N h
                wall_speed2 = vn ** 2 - 2.0 * (dvn / h) * depth if depth < 0.0 else vn ** 2
                resting = wall_speed2 <= 0.0 or vn >= 3.0 * dvn
                v[i] = v_t + (0.0 if resting else kr * np.sqrt(wall_speed2)) * nrm
                contacts += 1
            if depth < 0.0:
                x[i] = x[i] - depth * nrm  # back onto the plane
        for _ in range(64):
            moved = False
            for p, nrm, kr in walls:
                depth = (x[i] - p) @ nrm
                if depth < -1e-12:
                    moved = True
                    if nrm @ v[i] < 0.0:  # a repeated pass adds no contact
                        v_n = (nrm @ v[i]) * nrm
                        v[i] = v[i] - v_n - kr * v_n
                    x[i] = x[i] - depth * nrm
            if not moved:
                break
    return x, v, contacts


def oracle_substep(scene, method, x, v, t, ctrl, h):
    """One substep of ``method`` from its textbook definition on y = [x, v], then collisions."""
    acc = lambda x_, v_, t_: oracle_accel(scene, x_, v_, t_, ctrl)  # noqa: E731
    if method == "euler":  # y <- y + h f(y)
        x1, v1 = x + h * v, v + h * acc(x, v, t)
    elif method == "semi_implicit_euler":  # v <- v + h a(x, v); x <- x + h v_new
        v1 = v + h * acc(x, v, t)
        x1 = x + h * v1
    elif method == "midpoint":  # y <- y + h f(y + h/2 f(y))
        xm, vm = x + 0.5 * h * v, v + 0.5 * h * acc(x, v, t)
        x1, v1 = x + h * vm, v + h * acc(xm, vm, t + 0.5 * h)
    elif method == "rk4":  # y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4)
        k1x, k1v = v, acc(x, v, t)
        k2x, k2v = v + 0.5 * h * k1v, acc(x + 0.5 * h * k1x, v + 0.5 * h * k1v, t + 0.5 * h)
        k3x, k3v = v + 0.5 * h * k2v, acc(x + 0.5 * h * k2x, v + 0.5 * h * k2v, t + 0.5 * h)
        k4x, k4v = v + h * k3v, acc(x + h * k3x, v + h * k3v, t + h)
        x1 = x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        v1 = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    elif method == "verlet":
        # velocity Verlet: x1 = x + h v + h^2/2 a0, v1 = v + h/2 (a0 + a1); the velocity-dependent
        # forces in a1 see the Euler-predicted v + h a0 (documented in physics.integrators.verlet)
        a0 = acc(x, v, t)
        x1 = x + h * v + 0.5 * h * h * a0
        v1 = v + 0.5 * h * (a0 + acc(x1, v + h * a0, t + h))
    else:
        raise AssertionError(method)
    return oracle_collide(scene, x1, v1, v, h)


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
    x1, v1, contacts = oracle_substep(scene, method, x0, v0, t0, np.array(scene["ctrl"]), h)
    assert contacts >= 1  # the scene is built so that walls act in this substep
    np.testing.assert_allclose(system.x[0], x1, **TOL)
    np.testing.assert_allclose(system.v[0], v1, **TOL)
    assert system.contacts[0] == contacts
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
