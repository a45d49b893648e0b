"""The walls' contact model (``physics/collisions.py``) against closed forms and the reference.

* Random impacts without forces: the exact path (reflections at the exact times, slow arrivals
  stopped) is a closed form for every integrator, since free flight is exact for all of them.
* Impact times located to the integrator's order: a ball with drag thrown at the floor, against
  the DOP853 reference of ``particle_gym.bench.reference``.
* Bounce apex heights k_r^(2n) h0 with the envs' default step.
* Implicit Euler with stiff springs between walls through the env.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import particle_gym  # noqa: F401  (registers the envs)
from particle_gym.bench import reference
from particle_gym.bench.scenes import Scene
from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem
from particle_gym.physics.collisions import REST_SPEED, TOUCH

ALL = list(INTEGRATORS)
KR = 0.7


def box(dim, restitution=KR, gravity=None, drag=0.0):
    """One particle in the box [-1, 1]^d."""
    b = ModelBuilder(dim=dim)
    b.add_particle(np.zeros(dim), 0.5)
    if gravity is not None:
        b.add_gravity(gravity)
    if drag:
        b.add_drag(drag)
    b.add_box(-np.ones(dim), np.ones(dim), restitution=restitution)
    return b.finalize()


def exact_path(x, v, h, kr=KR, rest_speed=REST_SPEED):
    """(x, v, impacts, arrivals) after h seconds of force-free flight in the box [-1, 1]^d from one
    particle's x, v (d,): the earliest wall crossing at a time, reflected there,
    v_n <- -k_r v_n, or stopped, v_n <- 0, if it arrives at most ``rest_speed`` fast."""
    x, v = x.copy(), v.copy()
    left, impacts, arrivals = h, 0, 0
    while True:
        times = np.full(x.shape, np.inf)
        out = v > 0.0
        times[out] = (1.0 - x[out]) / v[out]
        times[v < 0.0] = (-1.0 - x[v < 0.0]) / v[v < 0.0]
        k = int(np.argmin(times))
        if times[k] > left:
            return x + left * v, v, impacts, arrivals
        x += times[k] * v
        x[k] = math.copysign(1.0, v[k])
        left -= times[k]
        arrivals += 1
        if abs(v[k]) > rest_speed:
            v[k] = -kr * v[k]
            impacts += 1
        else:
            v[k] = 0.0


@pytest.mark.parametrize("integrator", ALL)
@pytest.mark.parametrize("dim", [2, 3])
def test_random_impacts_follow_the_exact_path(rng, integrator, dim):
    """10^4 systems with speeds up to 100 m/s, one substep of 10 ms in which most hit one wall
    or more: the located impact times, the response V' = V_T - k_r V_N (tangential velocity
    kept), no particle behind a wall, kinetic energy never grows."""
    num, chunk = 10_000, 25  # in batches of 25: one-lane blocks, the kernels other tests use
    h = 0.01
    direction = rng.normal(size=(num, 1, dim))
    v0 = (10.0 ** rng.uniform(-1.5, 2.0, (num, 1, 1)) * direction
          / np.linalg.norm(direction, axis=2, keepdims=True))
    # each heads for a wall w (axis, side) that it reaches within up to 1.5 substeps
    x0 = rng.uniform(-0.99, 0.99, (num, 1, dim))
    rows, axis = np.arange(num), rng.integers(0, dim, num)
    side = rng.choice([-1.0, 1.0], num)
    v0[rows, 0, axis] = side * np.abs(v0[rows, 0, axis])
    reach = np.minimum(1.98, rng.uniform(0.0, 1.5, num) * np.abs(v0[rows, 0, axis]) * h)
    x0[rows, 0, axis] = side * (1.0 - reach)
    system = ParticleSystem(box(dim), num_envs=chunk, integrator=integrator)
    x1, v1 = np.empty_like(x0), np.empty_like(v0)
    impacts_seen, fixes = np.empty(num, dtype=np.int64), 0
    for first in range(0, num, chunk):
        part = slice(first, first + chunk)
        system.x[:] = x0[part]
        system.v[:] = v0[part]
        system.step(h, 1)
        x1[part], v1[part] = system.x, system.v
        impacts_seen[part] = system.impacts
        fixes += int(system.fixes.sum())
    exact = [exact_path(x0[e, 0], v0[e, 0], h) for e in range(num)]
    x_exact = np.array([p[0] for p in exact])
    v_exact = np.array([p[1] for p in exact])
    impacts = np.array([p[2] for p in exact])
    arrivals = np.array([p[3] for p in exact])
    # most reach a wall, a third bounce (the others arrive slower than the 1 m/s rest speed and
    # stop), some in a corner
    assert (arrivals > 0).mean() > 0.5 and (impacts > 0).mean() > 0.3 and impacts.max() >= 2
    # the event cap was never reached: the last line of defence did not fire
    assert fixes == 0
    np.testing.assert_array_equal(impacts_seen, impacts)
    np.testing.assert_allclose(x1[:, 0], x_exact, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v1[:, 0], v_exact, rtol=1e-12, atol=1e-12)
    assert np.abs(x1).max() <= 1.0 + TOUCH  # nothing behind a wall
    ke0 = (v0 ** 2).sum(axis=(1, 2))
    ke1 = (v1 ** 2).sum(axis=(1, 2))
    assert np.all(ke1 <= ke0 * (1.0 + 1e-14))


def thrown_at_the_floor(num_actions):
    """A ball with drag and gravity thrown at the floor of the box: it bounces off the floor
    and then a side wall in 1 s."""
    model = box(2, restitution=0.8, gravity=[0.0, -9.81], drag=0.3)
    x0 = np.array([[-0.5, 0.5]])
    v0 = np.array([[4.0, -8.0]])
    controls = np.zeros((num_actions, 1, 2))
    return model, Scene("thrown", "a ball thrown at the floor", model, x0, v0, controls,
                        1.0 / num_actions)


@pytest.mark.parametrize("integrator", ["semi_implicit_euler", "midpoint", "rk4", "verlet"])
def test_located_impacts_keep_the_integrators_order(integrator):
    """The final state after 2 bounces converges at the method's order against the DOP853
    reference (1e-12), which locates its impacts as events: the walls no longer cap it at
    first order."""
    model, scene = thrown_at_the_floor(10)
    ref = reference.solve(scene)
    assert ref.impacts == 2
    errors = []
    grid = (4, 8, 16, 32)
    for substeps in grid:
        system = ParticleSystem(model, integrator=integrator)
        system.x[0] = scene.x0
        system.v[0] = scene.v0
        for _ in range(scene.num_actions):
            system.step(scene.ctrl_dt / substeps, substeps)
        errors.append(float(np.abs(system.x[0] - ref.x[-1]).max()))
    order = -np.polyfit(np.log(grid), np.log(errors), 1)[0]
    print(f"{integrator}: errors {errors}, fitted order {order:.2f}")
    assert order >= 0.8 * INTEGRATORS[integrator].order


def bounce_apexes(integrator, h, kr=0.8, h0=1.0):
    """Apex heights y + v_y^2 / (2 g) of a ball dropped from h0 onto the floor, after each
    bounce whose impact speed exceeds the rest speed."""
    g = 9.81
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, h0], 1.0)
    b.add_gravity([0.0, -g])
    b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=kr)
    system = ParticleSystem(b.finalize(), integrator=integrator)
    speeds = math.sqrt(2.0 * g * h0) * kr ** np.arange(60)
    bounces = int((speeds > REST_SPEED).sum())  # impacts before the ball comes to rest
    apexes = []
    while len(apexes) < bounces and system.t[0] < 6.0:  # (the ball is at rest after 5 s)
        system.step(h, 1)
        if system.impacts[0]:
            y, vy = system.x[0, 0, 1], system.v[0, 0, 1]
            apexes.append(y + vy * vy / (2.0 * g))
    return np.array(apexes), h0 * kr ** (2 * np.arange(1, bounces + 1))


def test_bounce_apexes_with_the_envs_default_step():
    """rk4 at the envs' default step (3 substeps of a 50 ms action): every bounce above the
    rest speed (16 of them from 1 m at k_r = 0.8) within 1e-6 of k_r^(2n) h0. (Constant
    gravity is integrated exactly by rk4, so what is left is the location of the impacts.)"""
    apexes, expected = bounce_apexes("rk4", 0.05 / 3)
    assert len(apexes) == len(expected) >= 5
    np.testing.assert_allclose(apexes, expected, rtol=1e-6)


@pytest.mark.parametrize("integrator", ["euler", "semi_implicit_euler", "implicit_euler"])
def test_bounce_apexes_of_the_first_order_methods_converge(integrator):
    """Their free flight under gravity is first order; the apex errors fall with h."""
    coarse = bounce_apexes(integrator, 1e-3)
    fine = bounce_apexes(integrator, 2.5e-4)
    err_coarse = np.abs(coarse[0][:5] / coarse[1][:5] - 1.0).max()
    err_fine = np.abs(fine[0][:5] / fine[1][:5] - 1.0).max()
    assert err_fine <= err_coarse / 4.0 ** 0.8


@pytest.mark.parametrize("stiffness", [1e5, 1e6, 1e7])
def test_implicit_euler_with_stiff_springs_between_walls(stiffness):
    """One implicit substep per 50 ms action with springs of up to 1e7 N/m (h omega up to
    ~700): held particles are kept on the floor inside the solve, so no spring is crushed by a
    wall after it. 10^4 random actions: nothing diverges, everything finite, the energy never
    exceeds the reset's plus the control's work, and the last line of defence never fires."""
    env = gym.make("particle_gym/ChainReach-v0", integrator="implicit_euler",
                   spring_stiffness=stiffness, substeps=1)
    batch = env.unwrapped.batch
    env.action_space.seed(0)
    obs, info = env.reset(seed=0)
    budget = info["energy"]
    impacts = resting = 0
    for _ in range(10_000):
        x_before = batch.system.x[0].copy()
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        budget += float((batch.system.control[0] * (batch.system.x[0] - x_before)).sum())
        assert not info["diverged"]
        assert info["n_fixes"] == 0  # every impact located, no held particle pushed in
        assert np.all(np.isfinite(obs))
        assert info["energy"] <= budget + 1e-9 * abs(budget)
        impacts += info["n_impacts"]
        resting += info["n_resting"]
        if terminated or truncated:
            obs, info = env.reset()
            budget = info["energy"]
    assert impacts > 100 and resting > 1000  # it did bounce and lie on the walls


@pytest.mark.parametrize("dim", [2, 3])
def test_implicit_euler_keeps_a_braced_chain_on_the_floor_inside_the_solve(dim):
    """A spring graph that is not a chain (each particle also tied to the one after next, so
    the matrix is banded, not block-tridiagonal) lying on the floor, pushed about at random:
    implicit Euler keeps its held particles on the floor inside the banded solve as it does a
    chain's, so the last line of defence never fires and no particle sinks."""
    n = 6
    b = ModelBuilder(dim=dim)
    for i in range(n):
        b.add_particle(np.eye(dim)[0] * (0.2 * i - 0.5) + np.eye(dim)[1] * 0.05, 0.1)
    for i in range(n - 1):
        b.add_spring(i, i + 1, stiffness=200.0, damping=0.5, rest_length=0.2)
    for i in range(n - 2):
        b.add_spring(i, i + 2, stiffness=100.0, damping=0.5, rest_length=0.4)
    b.add_gravity(-9.81 * np.eye(dim)[1])
    lower = np.full(dim, -1.0)
    lower[1] = 0.0
    b.add_box(lower, np.full(dim, 1.0), restitution=0.8)
    system = ParticleSystem(b.finalize(), 4, "implicit_euler", parallel=False)
    rng = np.random.default_rng(3)
    resting = 0
    for _ in range(500):
        system.control[:] = rng.uniform(-0.3, 0.3, system.control.shape)
        system.step(0.01, 2)
        assert system.fixes.sum() == 0 and system.healthy.all()
        assert system.x[..., 1].min() >= -1e-9
        resting += int((system.contacts - system.impacts).sum())
    assert resting > 1000  # it lay on the floor


@pytest.mark.parametrize(("rest_speed", "impacts"), [(REST_SPEED, 0), (0.5, 8)])
def test_env_rest_speed_decides_between_bounce_and_rest(rest_speed, impacts):
    """The straight chain of ChainReach-v0 (4 particles, springs at rest length) dropped from 3 cm
    with no push lands at about 0.76 m/s (sqrt(2 g h), a little less with drag). At the default
    rest speed (1 m/s) every particle stops on the floor at once; at 0.5 m/s each one bounces
    (k_r = 0.8: up at about 0.6 m/s, back at about 0.59) and stops at its second landing (0.47
    m/s): 2 impacts per particle. ``info`` counts the impacts apart from the resting contacts."""
    env = gym.make("particle_gym/ChainReach-v0", rest_speed=rest_speed)
    env.reset(seed=0)
    x, _ = env.unwrapped.get_state()
    x[:, 0] = np.arange(4) * 0.2 - 0.3
    x[:, 1] = 0.03
    env.unwrapped.set_state(x, np.zeros_like(x))
    counted = resting = 0
    for _ in range(20):  # 1 s
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        counted += info["n_impacts"]
        resting += info["n_resting"]
        assert info["n_fixes"] == 0
    assert counted == impacts
    assert resting > 0
    y, vy = env.unwrapped.get_state()[0][:, 1], env.unwrapped.get_state()[1][:, 1]
    assert np.all(np.abs(y) <= 1e-9) and np.all(np.abs(vy) <= 1e-6)  # lying on the floor


def test_env_info_counts_the_last_line_of_defence():
    """A box 1 mm high, elastic walls, every arrival a bounce (rest_speed 0), the chain moving
    up at 10 m/s: about 60 crossings per particle in each 6.25 ms substep, beyond the cap of
    located impacts. ``info["n_fixes"]`` reports what the last line of defence then did, the
    same count as ``ParticleSystem.step`` on the same model and state (the same physics,
    bitwise); no particle is left outside the box."""
    env = gym.make("particle_gym/ChainReach-v0", box_size=(2.0, 0.001), rest_speed=0.0,
                   restitution=1.0, gravity=0.0, drag=0.0)
    env.reset(seed=0)
    x, v = env.unwrapped.get_state()
    x[:, 1] = 0.0005
    v[:] = 0.0
    v[:, 1] = 10.0
    env.unwrapped.set_state(x, v)
    batch = env.unwrapped.batch
    alone = ParticleSystem(batch.system.model, 1, batch.system.integrator)
    alone.x[0], alone.v[0], alone.t[0] = x, v, batch.system.t[0]
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    alone.step(batch.h, batch.substeps)
    assert info["n_fixes"] > 0 and not info["diverged"]
    assert (info["n_fixes"], info["n_impacts"]) == (alone.fixes[0], alone.impacts[0])
    assert np.array_equal(batch.system.x[0], alone.x[0])
    y = batch.system.x[0, :, 1]
    assert np.all((y >= -TOUCH) & (y <= 0.001 + TOUCH))
