"""ModelBuilder / ParticleSystem validation: every bad input is a ValueError that names
the parameter, the valid range and the value; good input builds a frozen, minimal Model."""

from __future__ import annotations

import json
import math
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from particle_gym.physics import ModelBuilder, ParticleSystem

NAN = math.nan
INF = math.inf


def two_particles(dim: int = 2) -> ModelBuilder:
    b = ModelBuilder(dim=dim)
    b.add_particle(np.zeros(dim), mass=1.0)
    b.add_particle(np.ones(dim), mass=2.0)
    return b


# --- particles -------------------------------------------------------------------------------

@pytest.mark.parametrize("mass, pattern", [
    (0.0, r"mass must be in \(0, inf\), got 0\.0"),
    (-1.5, r"mass must be in \(0, inf\), got -1\.5"),
    (NAN, r"mass must be a finite real number in \(0, inf\), got nan"),
    (INF, r"mass must be a finite real number in \(0, inf\), got inf"),
    (-INF, r"mass must be a finite real number in \(0, inf\), got -inf"),
    ("heavy", r"mass must be a real number in \(0, inf\), got 'heavy'"),
])
def test_bad_mass(mass, pattern):
    with pytest.raises(ValueError, match=pattern):
        ModelBuilder(dim=2).add_particle([0.0, 0.0], mass=mass)


@pytest.mark.parametrize("position, velocity, pattern", [
    ([0.0, NAN], None, r"position must be finite, got \[0\.0, nan\]"),
    ([INF, 0.0], None, r"position must be finite, got \[inf, 0\.0\]"),
    ([0.0, 0.0], [0.0, -INF], r"velocity must be finite, got \[0\.0, -inf\]"),
    ([0.0, 0.0, 0.0], None, r"position must have shape \(2,\), got shape \(3,\)"),
    ([0.0, 0.0], [1.0], r"velocity must have shape \(2,\), got shape \(1,\)"),
])
def test_bad_particle_vectors(position, velocity, pattern):
    with pytest.raises(ValueError, match=pattern):
        ModelBuilder(dim=2).add_particle(position, mass=1.0, velocity=velocity)


def test_rejected_particle_leaves_no_partial_entry():
    # regression: add_particle used to append the mass before checking position and velocity,
    # so after a rejected call the mass and position lists had different lengths
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], mass=1.0)
    with pytest.raises(ValueError, match="position"):
        b.add_particle([0.0, NAN], mass=1.0)
    with pytest.raises(ValueError, match="velocity"):
        b.add_particle([0.0, 0.0], mass=1.0, velocity=[1.0, 2.0, 3.0])
    assert b.add_particle([1.0, 0.0], mass=3.0) == 1
    model = b.finalize()
    np.testing.assert_array_equal(model.particle_mass, [1.0, 3.0])
    np.testing.assert_array_equal(model.initial_position, [[0.0, 0.0], [1.0, 0.0]])
    assert model.initial_velocity.shape == (2, 2)


@pytest.mark.parametrize("dim", [0, 1, 4, 2.0, "2", True])
def test_bad_dim(dim):
    with pytest.raises(ValueError, match=r"dim must be an integer in \[2, 3\], got"):
        ModelBuilder(dim=dim)


def test_empty_model():
    with pytest.raises(ValueError, match=r"at least 1 particle, got 0"):
        ModelBuilder(dim=3).finalize()


# --- springs ---------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, pattern", [
    (dict(stiffness=-1.0), r"stiffness must be in \[0, inf\), got -1\.0"),
    (dict(stiffness=NAN), r"stiffness must be a finite real number in \[0, inf\), got nan"),
    (dict(stiffness=INF), r"stiffness must be a finite real number in \[0, inf\), got inf"),
    (dict(stiffness=1.0, damping=-0.1), r"damping must be in \[0, inf\), got -0\.1"),
    (dict(stiffness=1.0, damping=NAN), r"damping must be a finite real number .*got nan"),
    (dict(stiffness=1.0, rest_length=0.0), r"rest_length must be in \(0, inf\), got 0\.0"),
    (dict(stiffness=1.0, rest_length=-2.0), r"rest_length must be in \(0, inf\), got -2\.0"),
    (dict(stiffness=1.0, rest_length=INF), r"rest_length must be a finite real .*got inf"),
])
def test_bad_spring_parameters(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        two_particles().add_spring(0, 1, **kwargs)


def test_default_rest_length_of_coincident_particles_is_rejected():
    # the default rest length is the current distance; 0 is not a valid rest length
    b = ModelBuilder(dim=2)
    b.add_particle([0.5, 0.5], mass=1.0)
    b.add_particle([0.5, 0.5], mass=1.0)
    with pytest.raises(ValueError, match=r"rest_length must be in \(0, inf\), got 0\.0"):
        b.add_spring(0, 1, stiffness=1.0)
    # an explicit positive rest length is allowed for coincident endpoints
    b.add_spring(0, 1, stiffness=1.0, rest_length=0.1)


@pytest.mark.parametrize("i, j, pattern", [
    (1, 1, r"spring endpoints must be two different particles, got i = j = 1"),
    (0, 2, r"spring endpoint j must be an integer in \[0, 1\], got 2"),
    (-1, 0, r"spring endpoint i must be an integer in \[0, 1\], got -1"),
    (0.0, 1, r"spring endpoint i must be an integer in \[0, 1\], got 0\.0"),
    (0, True, r"spring endpoint j must be an integer in \[0, 1\], got True"),
])
def test_bad_spring_endpoints(i, j, pattern):
    with pytest.raises(ValueError, match=pattern):
        two_particles().add_spring(i, j, stiffness=1.0)


def test_spring_needs_two_particles():
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], mass=1.0)
    with pytest.raises(ValueError, match=r"at least 2 particles"):
        b.add_spring(0, 0, stiffness=1.0)


# --- walls -----------------------------------------------------------------------------------

@pytest.mark.parametrize("restitution, pattern", [
    (-0.01, r"restitution must be in \[0, 1\], got -0\.01"),
    (1.5, r"restitution must be in \[0, 1\], got 1\.5"),
    (NAN, r"restitution must be a finite real number in \[0, 1\], got nan"),
])
def test_bad_restitution(restitution, pattern):
    with pytest.raises(ValueError, match=pattern):
        ModelBuilder(dim=2).add_wall([0.0, 0.0], [0.0, 1.0], restitution=restitution)
    with pytest.raises(ValueError, match=pattern):
        ModelBuilder(dim=2).add_box([0.0, 0.0], [1.0, 1.0], restitution=restitution)


@pytest.mark.parametrize("restitution", [0.0, 1.0])
def test_restitution_bounds_are_allowed(restitution):
    ModelBuilder(dim=2).add_wall([0.0, 0.0], [0.0, 1.0], restitution=restitution)


@pytest.mark.parametrize("normal, pattern", [
    ([0.0, 0.0, 0.0], r"wall normal must be a non-zero vector .*got \[0\.0, 0\.0, 0\.0\]"),
    ([0.0, 1e-13, 0.0], r"wall normal must be a non-zero vector .*got \[0\.0, 1e-13, 0\.0\]"),
    ([0.0, NAN, 1.0], r"wall normal must be finite, got \[0\.0, nan, 1\.0\]"),
    ([0.0, 1.0], r"wall normal must have shape \(3,\), got shape \(2,\)"),
])
def test_bad_wall_normal(normal, pattern):
    with pytest.raises(ValueError, match=pattern):
        ModelBuilder(dim=3).add_wall([0.0, 0.0, 0.0], normal, restitution=0.5)


def test_bad_wall_point_and_box():
    with pytest.raises(ValueError, match=r"wall point must be finite, got \[inf, 0\.0\]"):
        ModelBuilder(dim=2).add_wall([INF, 0.0], [0.0, 1.0], restitution=0.5)
    with pytest.raises(ValueError, match=r"box upper must exceed box lower on every axis"):
        ModelBuilder(dim=2).add_box([0.0, 0.0], [1.0, 0.0], restitution=0.5)
    with pytest.raises(ValueError, match=r"box lower must be finite, got \[nan, 0\.0\]"):
        ModelBuilder(dim=2).add_box([NAN, 0.0], [1.0, 1.0], restitution=0.5)


def test_wall_normal_is_normalised():
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 1.0], mass=1.0)
    b.add_wall([0.0, 0.0], [3.0, 4.0], restitution=0.5)
    np.testing.assert_allclose(b.finalize().wall_normal, [[0.6, 0.8]], rtol=0, atol=1e-15)


@pytest.mark.parametrize("epsilon, pattern", [
    (-1e-3, r"rest_speed must be in \[0, inf\), got -0\.001"),
    (NAN, r"rest_speed must be a finite real number .*got nan"),
    (INF, r"rest_speed must be a finite real number .*got inf"),
])
def test_bad_rest_speed(epsilon, pattern):
    with pytest.raises(ValueError, match=pattern):
        ModelBuilder(dim=2).set_rest_speed(epsilon)


# --- force fields ----------------------------------------------------------------------------

@pytest.mark.parametrize("call, pattern", [
    (lambda b: b.add_gravity([0.0, NAN]), r"gravity must be finite, got \[0\.0, nan\]"),
    (lambda b: b.add_gravity([0.0, -9.81, 0.0]),
     r"gravity must have shape \(2,\), got shape \(3,\)"),
    (lambda b: b.add_drag(-0.1), r"drag must be in \[0, inf\), got -0\.1"),
    (lambda b: b.add_drag(INF), r"drag must be a finite real number in \[0, inf\), got inf"),
    (lambda b: b.add_attractor([NAN, 0.0], 1.0), r"attractor center must be finite"),
    (lambda b: b.add_attractor([0.0, 0.0], INF),
     r"attractor strength must be a finite real number in \(-inf, inf\), got inf"),
    (lambda b: b.add_attractor([0.0, 0.0], 1.0, softening=0.0),
     r"attractor softening must be in \(0, inf\), got 0\.0"),
    (lambda b: b.add_wind([NAN, 0.0], [0.0, 0.0], 1.0), r"wind base must be finite"),
    (lambda b: b.add_wind([0.0, 0.0], [0.0, INF], 1.0), r"wind amplitude must be finite"),
    (lambda b: b.add_wind([0.0, 0.0], [0.0, 1.0], -2.0),
     r"wind frequency must be in \[0, inf\), got -2\.0"),
    (lambda b: b.add_wind([0.0, 0.0], [0.0, 1.0], NAN), r"wind frequency must be a finite"),
    (lambda b: b.add_wind([0.0, 0.0], [0.0, 1.0], 1.0, phase=INF),
     r"wind phase must be a finite real number in \(-inf, inf\), got inf"),
])
def test_bad_force_fields(call, pattern):
    with pytest.raises(ValueError, match=pattern):
        call(two_particles())


# --- ParticleSystem arguments ----------------------------------------------------------------

@pytest.mark.parametrize("kwargs, pattern", [
    (dict(num_envs=0), r"num_envs must be an integer in \[1, inf\), got 0"),
    (dict(num_envs=2.0), r"num_envs must be an integer in \[1, inf\), got 2\.0"),
    (dict(integrator="leapfrog"), r"integrator must be one of \[.*'rk4'.*\], got 'leapfrog'"),
    (dict(parallel="yes"), r"parallel must be True, False or \"auto\", got 'yes'"),
    (dict(speed_limit=-1.0), r"speed_limit must be in \(0, inf\), got -1\.0"),
    (dict(speed_limit=NAN), r"speed_limit must be a finite real number in \(0, inf\), got nan"),
])
def test_bad_system_arguments(kwargs, pattern):
    model = two_particles().finalize()
    with pytest.raises(ValueError, match=pattern):
        ParticleSystem(model, **kwargs)


# --- what a good model is --------------------------------------------------------------------

def test_model_holds_only_what_the_scene_needs():
    b = two_particles(dim=2)
    b.add_spring(0, 1, stiffness=10.0)
    model = b.finalize()
    assert model.dim == 2
    assert model.initial_position.shape == (2, 2)  # a 2-D scene stores two coordinates
    # a kind of object the scene does not have is a bundle of zero rows: no loop runs for it
    assert model.gravity.acceleration.shape == (0, 2) and model.walls.normal.shape == (0, 2)
    assert model.springs.stiffness.shape == (1,)
    # the first version's flat names read as empty arrays of the right shape
    for name in ["gravity_acceleration", "attractor_center", "wind_base", "wind_amplitude",
                 "wall_point", "wall_normal"]:
        assert getattr(model, name).shape == (0, 2), name
    for name in ["drag_coefficient", "attractor_strength", "wind_angular_frequency",
                 "wall_restitution"]:
        assert getattr(model, name).shape == (0,), name
    assert model.num_springs == 1 and model.num_walls == 0
    np.testing.assert_allclose(model.spring_rest_length, [math.sqrt(2.0)], rtol=1e-15)


def test_model_is_frozen_and_steps_do_not_mutate_it():
    b = two_particles(dim=3)
    b.add_spring(0, 1, stiffness=10.0, damping=0.1)
    b.add_gravity([0.0, 0.0, -9.81])
    b.add_box([-5.0] * 3, [5.0] * 3, restitution=0.5)
    model = b.finalize()
    before = {f"{name}.{field}": value.copy()
              for name, bundle in model._asdict().items() if bundle is not None
              for field, value in bundle._asdict().items() if isinstance(value, np.ndarray)}
    assert len(before) == 4 + 1 + 1 + 4 + 3 + 4 + 3  # every bundle's arrays
    with pytest.raises(ValueError, match="read-only"):
        model.particles.mass[0] = 5.0
    with pytest.raises(AttributeError):
        model.springs = None
    system = ParticleSystem(model, num_envs=2)
    system.step(1e-2, 50)
    for k, v in before.items():
        name, field = k.split(".")
        np.testing.assert_array_equal(getattr(getattr(model, name), field), v, err_msg=k)
    # the state moved, and it is the system's, not the model's
    assert not np.array_equal(system.x[0], model.initial_position)


def test_a_model_without_attractors_says_so_in_its_type():
    """No attractors: the bundle is a NoAttractors, an Attractors with zero rows, whose type
    keeps the attractor loops out of the compile; with some, a plain Attractors."""
    from particle_gym.physics.model import Attractors, NoAttractors

    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 1.0], mass=1.0)
    bare = b.finalize()
    assert type(bare.attractors) is NoAttractors and isinstance(bare.attractors, Attractors)
    assert bare.attractors.strength.shape == (0,) and bare.attractors.center.shape == (0, 2)
    b.add_attractor([0.0, 0.0], 1.0)
    assert type(b.finalize().attractors) is Attractors


def test_a_model_without_walls_says_so_in_its_type():
    """No walls: the bundle is a NoWalls, a Walls with zero rows, whose type keeps the contact
    model out of the substep loop's compile; with some, a plain Walls, and ``without_walls`` and
    pickling keep the type."""
    from particle_gym.physics.model import NoWalls, Walls

    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 1.0], mass=1.0)
    bare = b.finalize()
    assert type(bare.walls) is NoWalls and isinstance(bare.walls, Walls)
    assert bare.walls.normal.shape == (0, 2) and bare.num_walls == 0
    assert type(pickle.loads(pickle.dumps(bare)).walls) is NoWalls
    b.add_box([-1.0, 0.0], [1.0, 2.0], 0.5)
    boxed = b.finalize()
    assert type(boxed.walls) is Walls and boxed.num_walls == 4
    assert type(boxed.without_walls().walls) is NoWalls


# a cold process steps a chain without walls and says which of the contact model's kernels it
# compiled
WALL_FREE_PROCESS = """
import json
from particle_gym.physics import ModelBuilder, ParticleSystem, collisions, lanes
b = ModelBuilder(dim=2)
for i in range(3):
    b.add_particle([0.1 * i, 1.0], mass=0.1)
b.add_spring(0, 1, 100.0, 1.0, 0.1)
b.add_spring(1, 2, 100.0, 1.0, 0.1)
b.add_gravity([0.0, -9.81])
system = ParticleSystem(b.finalize(), 2, "rk4")
system.step(1e-3, 10)
print(json.dumps({name: len(kernel.overloads) for name, kernel in (
    ("settle_contacts", collisions.settle_contacts),
    ("nearest_wall_depths", collisions.nearest_wall_depths),
    ("locate_impacts", lanes.locate_impacts), ("advance_batch", lanes.advance_batch))}))
"""


def test_a_model_without_walls_compiles_none_of_the_contact_model(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))  # empty: everything is compiled
    env.pop("NUMBA_DISABLE_JIT", None)
    out = subprocess.run([sys.executable, "-c", WALL_FREE_PROCESS], env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    compiled = json.loads(out.stdout.splitlines()[-1])
    assert compiled == {"settle_contacts": 0, "nearest_wall_depths": 0, "locate_impacts": 0,
                        "advance_batch": 1}
