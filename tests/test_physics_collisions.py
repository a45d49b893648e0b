"""Point-plane walls: located single impacts and slow arrivals against tilted planes (the
handout's response at the crossing time), no particle behind a wall after any substep for random
high-speed impacts, contact counts, and bounce heights k_r^(2n) h0."""

from __future__ import annotations

import numpy as np
import pytest

from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem
from particle_gym.physics.collisions import MAX_EVENTS_PER_SUBSTEP, TOUCH

INTEGRATOR_NAMES = list(INTEGRATORS)
TOL = dict(rtol=1e-12, atol=1e-12)


def depths(system: ParticleSystem) -> np.ndarray:
    """(num_envs, n, n_walls) signed distances (X - P) . N of every particle to every wall."""
    m = system.model
    return (np.einsum("enk,wk->enw", system.x, m.wall_normal)
            - np.einsum("wk,wk->w", m.wall_point, m.wall_normal)[None, None])


def random_unit(rng, dim):
    n = rng.normal(size=dim)
    return n / np.linalg.norm(n)


def tangent(rng, normal):
    t = rng.normal(size=normal.shape)
    t -= (t @ normal) * normal
    return t / np.linalg.norm(t)


# --- single impacts on arbitrary planes --------------------------------------------------------

# case: (signed distance of the free-flight end point to the plane, normal speed (m/s) or
#        None for 1..20 m/s heading in, what happens)
CASES = {
    "crosses_and_bounces": (-0.003, None, "bounce"),
    "crosses_slowly_and_stays": (-0.0005, 0.08, "rest"),
    "ends_short_of_the_plane": (0.02, None, "free"),
    "heads_out": (0.08, -5.0, "free"),
}


@pytest.mark.parametrize("method", INTEGRATOR_NAMES)
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("case", list(CASES))
def test_single_impact_on_tilted_plane(rng, method, dim, case):
    """Without forces every integrator flies straight, so the exact path is known: a particle
    whose free flight would end a depth D behind the plane meets it at s = h - D / |V_N| into
    the substep and leaves with V' = V_T - k_r V_N (handout), ending at X(s) + (h - s) V'; one
    slower than the rest speed (0.1 m/s) stops on the plane, V' = V_T, and slides on."""
    end_distance, normal_speed, outcome = CASES[case]
    h = 0.01
    for trial in range(8):
        unit = random_unit(rng, dim)
        normal = unit * rng.uniform(0.2, 5.0)  # any length: the builder normalises it
        point = rng.uniform(-2.0, 2.0, dim)
        kr = [0.0, 1.0][trial] if trial < 2 else float(rng.uniform(0.0, 1.0))
        speed = -rng.uniform(1.0, 20.0) if normal_speed is None else -normal_speed
        v0 = speed * unit + rng.uniform(-10.0, 10.0) * tangent(rng, unit)
        x1 = point + end_distance * unit + rng.uniform(-3.0, 3.0) * tangent(rng, unit)
        x0 = x1 - h * v0  # no forces: every integrator flies x0 -> x0 + h v0 = x1
        b = ModelBuilder(dim=dim)
        b.add_particle(x0, mass=0.3, velocity=v0)
        b.add_wall(point, normal, restitution=kr)
        system = ParticleSystem(b.finalize(), integrator=method)
        system.step(h, 1)
        x, v = system.x[0, 0], system.v[0, 0]
        v_n = (unit @ v0) * unit
        v_t = v0 - v_n
        if outcome == "free":
            v_expected, x_expected = v0, x1
        else:
            s = h - end_distance / (unit @ v0)  # the crossing time into the substep
            at_wall = x0 + s * v0
            v_expected = v_t - kr * v_n if outcome == "bounce" else v_t
            x_expected = at_wall + (h - s) * v_expected
        np.testing.assert_allclose(v, v_expected, **TOL)
        np.testing.assert_allclose(x, x_expected, **TOL)
        assert system.impacts[0] == int(outcome == "bounce")
        assert system.fixes[0] == 0
        if outcome == "rest":  # held on the plane: a resting contact in the substep
            assert abs((x - point) @ unit) < 1e-12
            assert system.contacts[0] == 1
        else:
            assert system.contacts[0] == system.impacts[0] or kr == 0.0


# --- random high-speed impacts -----------------------------------------------------------------

def high_speed_batch(chain_builder, rng, dim, method, num_envs=16):
    model = chain_builder(dim, 6, walls=True).finalize()  # box [-1, 2] x [0, 3] (x [-1, 2])
    system = ParticleSystem(model, num_envs=num_envs, integrator=method)
    # speeds of 1..1000 m/s: at h = 5 ms the fastest cross the 3 m box in one substep
    speed = 10.0 ** rng.uniform(0.0, 3.0, (num_envs, 6, 1))
    system.v[:] = speed * rng.normal(size=system.v.shape) / np.sqrt(dim)
    return system


@pytest.mark.parametrize("method", INTEGRATOR_NAMES)
@pytest.mark.parametrize("dim", [2, 3])
def test_no_particle_behind_a_box_wall_after_any_substep(chain_builder, rng, method, dim):
    system = high_speed_batch(chain_builder, rng, dim, method)
    total_contacts = 0
    deepest_before = 0.0
    for _ in range(150):
        # free flight over one substep tells how far the particles would have gone through
        deepest_before = min(deepest_before, float(
            (depths(system) + 5e-3 * np.einsum("enk,wk->enw", system.v,
                                                system.model.wall_normal)).min()))
        system.step(5e-3, 1)
        assert np.all(np.isfinite(system.x)) and np.all(np.isfinite(system.v))
        assert depths(system).min() >= -1e-12
        total_contacts += int(system.contacts.sum())
    assert deepest_before < -1.0  # impacts really were fast: metres past a wall in a substep
    assert total_contacts > 100


def rotated_box_model(angle: float):
    """A square of side 3 turned by ``angle`` rad: 4 walls, normals not on the axes."""
    b = ModelBuilder(dim=2)
    for i in range(6):
        b.add_particle([0.2 * i - 0.5, 0.0], mass=0.1)
    for i in range(5):
        b.add_spring(i, i + 1, stiffness=50.0, damping=0.1)
    for k in range(4):
        n = np.array([np.cos(angle + k * np.pi / 2), np.sin(angle + k * np.pi / 2)])
        b.add_wall(-1.5 * n, n, restitution=0.8)
    return b.finalize()


def triangle_model():
    """An equilateral triangle (inradius 1 m): walls meeting at 60 degrees."""
    b = ModelBuilder(dim=2)
    for i in range(6):
        b.add_particle([0.2 * i - 0.5, 0.0], mass=0.1)
    for k in range(3):
        angle = np.pi / 2 + k * 2 * np.pi / 3
        n = -np.array([np.cos(angle), np.sin(angle)])  # inward
        b.add_wall(-n, n, restitution=0.8)
    return b.finalize()


def worst_depth_random_impacts(model, rng, steps=200):
    system = ParticleSystem(model, num_envs=32, integrator="rk4")
    system.v[:] = rng.normal(0.0, 40.0, system.v.shape)
    worst = 0.0
    for _ in range(steps):
        system.step(5e-3, 1)
        worst = min(worst, float(depths(system).min()))
    return worst


def test_no_particle_behind_a_tilted_box_wall(rng):
    assert worst_depth_random_impacts(rotated_box_model(0.4), rng) >= -1e-12


def test_no_particle_behind_a_wall_where_walls_meet_at_60_degrees(rng):
    # moving a particle onto one wall can put it behind another here (0.14 m deep with a single
    # pass over the walls, measured before collide_substep repeated the passes)
    assert worst_depth_random_impacts(triangle_model(), rng) >= -1e-12


# --- contact counts ----------------------------------------------------------------------------

def test_contact_counts_of_a_particle_between_two_walls():
    # walls at x = -1 and x = 1, k_r = 1, start at 0 with speed s: impacts at t = (1 + 2 k)/s,
    # i.e. 1/3, 1, 5/3, 7/3, ... for |s| = 3 and 0.25, 0.75, ..., 2.25 for s = 4 (all far from
    # the ends of the calls below, so the O(h) timing of a discrete impact cannot matter)
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], mass=1.0)
    b.add_wall([-1.0, 0.0], [1.0, 0.0], restitution=1.0)
    b.add_wall([1.0, 0.0], [-1.0, 0.0], restitution=1.0)
    system = ParticleSystem(b.finalize(), num_envs=4, integrator="rk4")
    system.v[:, 0, 0] = [3.0, -3.0, 4.0, 0.0]
    system.step(1e-3, 2000)
    np.testing.assert_array_equal(system.contacts, [3, 3, 4, 0])
    np.testing.assert_array_equal(system.impacts, system.contacts)  # no forces: all impacts
    # counts are per call: t in (2, 2.4] holds one impact each for the moving particles
    system.step(1e-3, 400)
    np.testing.assert_array_equal(system.contacts, [1, 1, 1, 0])
    np.testing.assert_array_equal(system.impacts, system.contacts)
    np.testing.assert_allclose(np.abs(system.v[:, 0, 0]), [3.0, 3.0, 4.0, 0.0], rtol=1e-12)


# --- bounce heights ----------------------------------------------------------------------------

def apex_heights(method, h, kr=0.8, h0=1.0, t_end=3.0):
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, h0], mass=1.0)
    b.add_gravity([0.0, -9.81])
    b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=kr)
    system = ParticleSystem(b.finalize(), integrator=method)
    apexes, vy_before = [], 0.0
    for _ in range(int(round(t_end / h))):
        system.step(h, 1)
        vy = system.v[0, 0, 1]
        if vy_before > 0.0 >= vy:  # the apex from this substep's state: y + v_y^2 / (2 g)
            apexes.append(system.x[0, 0, 1] + vy * vy / (2.0 * 9.81))
        vy_before = vy
    return np.array(apexes[:4])


@pytest.mark.parametrize("method", ["semi_implicit_euler", "rk4"])
def test_bounce_heights_are_kr_squared_powers(method):
    """After n bounces the apex is k_r^(2n) h0. The impacts are located in time, so what is
    left is the flight: exact for rk4 under constant gravity, first order for semi-implicit
    Euler (whose error must fall with h)."""
    kr, h0 = 0.8, 1.0
    expected = kr ** (2 * np.arange(1, 5)) * h0
    errors = {}
    for h in (1e-3, 1e-4):
        apexes = apex_heights(method, h, kr, h0)
        assert apexes.shape == (4,)
        errors[h] = np.abs(apexes / expected - 1.0)
    print(method, errors)
    if method == "rk4":
        assert errors[1e-3].max() < 1e-9
    else:
        assert errors[1e-4].max() < errors[1e-3].max() / 5.0


@pytest.mark.parametrize("method", INTEGRATOR_NAMES)
def test_a_dropped_ball_makes_impacts_then_resting_contacts(method):
    """Dropped from 0.2 m onto a floor with k_r = 0.5: it lands at sqrt(2 g 0.2) = 1.98 m/s and
    each bounce halves that, so with a rest speed of 0.1 m/s landings 1 .. 5 are impacts and
    landing 6 (0.062 m/s) stops it (with 1.5 m/s, only the first is an impact); from then on it
    lies on the floor, making one resting contact per substep and no impact."""
    for rest_speed, impacts in ((0.1, 5), (1.5, 1)):
        b = ModelBuilder(dim=2)
        b.set_rest_speed(rest_speed)
        b.add_particle([0.0, 0.2], mass=1.0)
        b.add_gravity([0.0, -9.81])
        b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=0.5)
        system = ParticleSystem(b.finalize(), num_envs=1, integrator=method)
        h = 1e-3
        system.step(h, 3000)
        assert system.impacts[0] == impacts
        assert system.contacts[0] > system.impacts[0]
        system.step(h, 500)  # lying on the floor
        assert system.impacts[0] == 0
        assert system.contacts[0] == 500
        assert system.fixes[0] == 0
        assert system.x[0, 0, 1] == 0.0 and system.v[0, 0, 1] == 0.0


@pytest.mark.parametrize("method", INTEGRATOR_NAMES)
def test_the_event_cap_hands_over_to_the_last_line_of_defence(method):
    """A particle at 100 m/s between two elastic walls 1 mm apart crosses one about 100 times in
    a 1 ms substep. The first MAX_EVENTS_PER_SUBSTEP impacts are located; then the rest of the
    substep is stepped through, the particle ends behind a wall, and the last line of defence
    puts it back on the plane with its bounce (one more impact) and counts a fix. It ends
    between the walls (to round-off: at most TOUCH behind one, the model's "on the plane"), and
    the walls gave it no energy."""
    b = ModelBuilder(dim=2)
    b.set_rest_speed(0.0)
    b.add_particle([0.0, 0.0005], mass=1.0, velocity=[0.0, 100.0])
    b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=1.0)
    b.add_wall([0.0, 0.001], [0.0, -1.0], restitution=1.0)
    system = ParticleSystem(b.finalize(), num_envs=1, integrator=method)
    system.x[0] = [0.0, 0.0005]
    system.v[0] = [0.0, 100.0]
    system.step(1e-3, 1)
    assert system.fixes[0] == 1
    assert system.impacts[0] == MAX_EVENTS_PER_SUBSTEP + 1
    assert -TOUCH <= system.x[0, 0, 1] <= 0.001 + TOUCH
    assert np.linalg.norm(system.v[0, 0]) <= 100.0
