"""The force objects of the handout, one function each, and the derivative evaluation.

Every function here works on a block of W systems stored lane-last, ``x[i, k, lane]`` =
coordinate k of particle i in system ``lane`` (see ``lanes.py``), so that the innermost loop of
every formula runs over the systems with unit stride and compiles to SIMD instructions. Shapes:
``x, v, ctrl, f, a``: (n, d, W); ``t``: (W,) s; ``tmp``: (>= 3, W) workspace. ``width`` = W
and ``dim`` = d are compile-time constants (``numba.literally``), so loops over lanes and axes
have constant trip counts.

The derivative evaluation (``accelerations``) follows the handout's derivEval loop: clear the
force accumulators, let each force object add its contribution, gather ``f/m``. For a particle
system the position part of the derivative is the velocity itself, so only ``a = f/m`` is
returned; the integrators read ``dx/dt = v`` from their stage velocities.

A force type is a bundle of the model (``model.py``), an ``add_<force>`` function here, and one
line in :func:`accelerations`; conservative forces also add their potential energy to
:func:`energy`, and the implicit solver adds their Jacobian (``implicit.py``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import literally
from numba.core.extending import overload

from particle_gym.physics.collisions import hold_on_walls
from particle_gym.physics.jit import INNER, LANE_FLAGS, kernel
from particle_gym.physics.model import (
    Attractors,
    Drag,
    Gravity,
    NoAttractors,
    Springs,
    Walls,
    Winds,
)


class Dynamics(NamedTuple):
    """What the derivative evaluation reads: the masses and the force bundles of a model, and
    which particles the walls hold (:func:`dynamics`). Smaller than the whole model, so a call
    of :func:`accelerations` passes fewer arrays (numba passes a bundle as all of its arrays'
    fields)."""

    mass: np.ndarray  # (n,) kg
    inv_mass: np.ndarray  # (n,) 1/kg
    gravity: Gravity
    drag: Drag
    springs: Springs
    attractors: Attractors
    winds: Winds
    walls: Walls
    held: np.ndarray  # (n_walls, n, W) 1.0 where wall w holds particle i (collisions.py)
    holds: np.ndarray  # (1 + 2 n_walls n,) int64: how many pairs are held in some lane, and which

    @classmethod
    def of(cls, model, held=None, holds=None) -> Dynamics:
        """The dynamics of ``model`` (from Python; compiled code uses :func:`dynamics`); by
        default of one system that no wall holds."""
        if held is None:
            held = np.zeros((model.num_walls, model.num_particles, 1))
        if holds is None:
            holds = np.zeros(1 + model.num_walls * model.num_particles, dtype=np.int64)
        return cls(model.particles.mass, model.particles.inv_mass, model.gravity, model.drag,
                   model.springs, model.attractors, model.winds, model.walls, held, holds)


@kernel(inline="always", **LANE_FLAGS)
def dynamics(model, held, holds):
    """The :class:`Dynamics` of ``model`` with the walls' holds ``held``, ``holds``."""
    return Dynamics(model.particles.mass, model.particles.inv_mass, model.gravity, model.drag,
                    model.springs, model.attractors, model.winds, model.walls, held, holds)

# Below this spring length (m) the spring direction is undefined and the spring adds no force.
SPRING_MIN_LENGTH = 1e-12


@kernel(inline="always", **LANE_FLAGS)
def spring_geometry(x, v, a, b, lane, dim):
    """(|l|^2 (m^2), l_dot . l (m^2/s)) of the spring between particles a and b in lane
    ``lane``, l = x_a - x_b, summed over the ``dim`` axes; shared by the spring force and the
    implicit solve's spring Jacobian. Inlined, so that a constant ``dim`` unrolls the sum."""
    length2 = 0.0
    ldot_l = 0.0
    for k in range(dim):
        lk = x[a, k, lane] - x[b, k, lane]
        length2 += lk * lk
        ldot_l += (v[a, k, lane] - v[b, k, lane]) * lk
    return length2, ldot_l


@kernel(inline="always", **LANE_FLAGS)
def add_gravity(gravity, mass, f, width, dim):
    """Uniform gravity (handout, "Gravity"): f_i += m_i G for every field G."""
    for g in range(gravity.acceleration.shape[0]):
        for i in range(f.shape[0]):
            for k in range(dim):
                weight = mass[i] * gravity.acceleration[g, k]
                for lane in range(width):
                    f[i, k, lane] += weight


@kernel(inline="always", **LANE_FLAGS)
def add_drag(drag, v, f, width, dim):
    """Viscous drag (handout, "Viscous drag"): f_i -= k_drag v_i."""
    for q in range(drag.coefficient.shape[0]):
        for i in range(f.shape[0]):
            for k in range(dim):
                for lane in range(width):
                    f[i, k, lane] -= drag.coefficient[q] * v[i, k, lane]


@kernel(inline="always", **LANE_FLAGS)
def add_springs(springs, x, v, f, width, dim):
    """Damped springs (handout, "Damped spring"), l = x_a - x_b:
    f_a = -[ks (|l| - r) + kd (l_dot . l)/|l|] l/|l|,  f_b = -f_a."""
    for s in range(springs.ij.shape[0]):
        a = springs.ij[s, 0]
        b = springs.ij[s, 1]
        ks = springs.stiffness[s]
        kd = springs.damping[s]
        rest = springs.rest_length[s]
        for lane in range(width):
            length2, ldot_l = spring_geometry(x, v, a, b, lane, dim)
            length = math.sqrt(length2)
            # scalar magnitude over |l|, so that f_a = -coef * l (no force when |l| ~ 0)
            coef = (ks * (length - rest) + kd * ldot_l / length) / length
            if not length > SPRING_MIN_LENGTH:
                coef = 0.0
            for k in range(dim):
                fk = coef * (x[a, k, lane] - x[b, k, lane])
                f[a, k, lane] -= fk
                f[b, k, lane] += fk


@kernel(**LANE_FLAGS)
def add_attractors(attractors, mass, x, f, tmp, width, dim):
    """Point attractors: f_i -= s m_i (x_i - c) / (|x_i - c|^2 + e^2)^1.5 (s < 0 repels)."""
    width = literally(width)
    dim = literally(dim)
    r2, scale = tmp[0], tmp[1]
    for c in range(attractors.strength.shape[0]):
        e2 = attractors.softening[c] * attractors.softening[c]
        for i in range(f.shape[0]):
            for lane in range(width):
                r2[lane] = 0.0
            for k in range(dim):
                for lane in range(width):
                    r2[lane] += (x[i, k, lane] - attractors.center[c, k]) ** 2
            for lane in range(width):
                scale[lane] = (attractors.strength[c] * mass[i]
                               / ((r2[lane] + e2) * math.sqrt(r2[lane] + e2)))
            for k in range(dim):
                for lane in range(width):
                    f[i, k, lane] -= scale[lane] * (x[i, k, lane] - attractors.center[c, k])


@kernel(**LANE_FLAGS)
def add_winds(winds, t, f, tmp, width, dim):
    """Uniform time-dependent forces: f_i += base + amplitude sin(omega t + phase)."""
    width = literally(width)
    dim = literally(dim)
    s_t = tmp[0]
    for w in range(winds.angular_frequency.shape[0]):
        for lane in range(width):
            s_t[lane] = math.sin(winds.angular_frequency[w] * t[lane] + winds.phase[w])
        for i in range(f.shape[0]):
            for k in range(dim):
                for lane in range(width):
                    f[i, k, lane] += winds.base[w, k] + winds.amplitude[w, k] * s_t[lane]


# --- attractors: nothing compiled for a model without them ------------------------------------
#
# A model without attractors holds a ``NoAttractors`` bundle (zero rows, its own type). The two
# functions below dispatch on that type when a caller is compiled: for such a bundle they are
# empty (no force, zero potential), and the attractor loops are never typed or compiled. (Winds
# are not treated so: ChainHold-v0 has them, and a type of its own for a model without winds
# would give it a compiled step of its own instead of the one the other stock tasks share.)


def attractor_forces(attractors, mass, x, f, tmp, width, dim):
    """f += the attractors' forces (:func:`add_attractors`). Compiled code only."""
    raise TypeError("attractor_forces is called from compiled code only")


def attractor_energy(attractors, particles, x):
    """The attractors' potential (J) of one system (:func:`attractor_potential`). Compiled
    code only."""
    raise TypeError("attractor_energy is called from compiled code only")


_CHOOSE = dict(jit_options=dict(LANE_FLAGS, **INNER), prefer_literal=True)


@overload(attractor_forces, **_CHOOSE)
def _attractor_forces(attractors, mass, x, f, tmp, width, dim):
    if attractors.instance_class is NoAttractors:
        return lambda attractors, mass, x, f, tmp, width, dim: None
    return lambda attractors, mass, x, f, tmp, width, dim: add_attractors(
        attractors, mass, x, f, tmp, width, dim)


@overload(attractor_energy, **_CHOOSE)
def _attractor_energy(attractors, particles, x):
    if attractors.instance_class is NoAttractors:
        return lambda attractors, particles, x: 0.0
    return lambda attractors, particles, x: attractor_potential(attractors, particles, x)


@kernel(forceinline=True, **LANE_FLAGS)
def accelerations(dyn, x, v, t, ctrl, f, a, tmp, width, dim):
    """Derivative evaluation for a block (the handout's derivEval): clear the force accumulators
    ``f``, let every force object add its contribution at state (x, v, t), gather ``a = f/m``;
    then the walls take the inward normal part of ``a`` off the particles they hold
    (``dyn.held``, ``collisions.hold_on_walls``), so ``a`` is the constrained acceleration while
    ``f`` stays the applied force.

    The control force ``ctrl`` (N, held constant over a step) is the first contribution; the
    model's force bundles follow (a kind the model does not have has zero rows). Outputs ``f``
    (N) and ``a`` (m/s^2), both (n, d, W). Inlined by LLVM into each caller, from one call site
    there (``forceinline``: a call passing the bundles costs about as much as a small chain's
    evaluation; the same goes for the attractor and wind calls below when a model has them).
    """
    n = x.shape[0]
    # 1. clear the accumulators; the control force is the first contribution
    for i in range(n):
        for k in range(dim):
            for lane in range(width):
                f[i, k, lane] = ctrl[i, k, lane]
    # 2. every force object adds its contribution. The chain's forces are compiled in; the
    # attractors and winds, which most scenes do not have, are functions of their own (compiled
    # into every caller of this function they made a large part of a cold compile,
    # docs/benchmarks.md, "Start-up"): the winds' called only when the model has some, the
    # attractors' not even compiled for a model without them
    add_gravity(dyn.gravity, dyn.mass, f, width, dim)
    add_drag(dyn.drag, v, f, width, dim)
    add_springs(dyn.springs, x, v, f, width, dim)
    attractor_forces(dyn.attractors, dyn.mass, x, f, tmp, width, dim)
    if dyn.winds.angular_frequency.shape[0] > 0:
        add_winds(dyn.winds, t, f, tmp, width, dim)
    # 3. gather: dv/dt = f/m (dx/dt = v needs no copy)
    inv_mass = dyn.inv_mass
    for i in range(n):
        for k in range(dim):
            for lane in range(width):
                a[i, k, lane] = f[i, k, lane] * inv_mass[i]
    # 4. the walls' contact force on the particles they hold (none for a free system)
    if dyn.holds[0] != 0:
        hold_on_walls(dyn.walls, dyn.held, dyn.holds, a, tmp, width, dim)


# --- energy (per system: x, v (n, d)) -------------------------------------------------------

@kernel(inline="always", **LANE_FLAGS)
def gravity_potential(gravity, particles, x):
    """U = -sum m G . x (J) of one system."""
    potential = 0.0
    for i in range(x.shape[0]):
        for k in range(x.shape[1]):
            for g in range(gravity.acceleration.shape[0]):
                potential -= particles.mass[i] * gravity.acceleration[g, k] * x[i, k]
    return potential


@kernel(inline="always", **LANE_FLAGS)
def attractor_potential(attractors, particles, x):
    """U = -sum s m / sqrt(|x - c|^2 + e^2) (J) of one system."""
    potential = 0.0
    for i in range(x.shape[0]):
        for c in range(attractors.strength.shape[0]):
            r2 = 0.0
            for k in range(x.shape[1]):
                r2 += (x[i, k] - attractors.center[c, k]) ** 2
            potential -= (attractors.strength[c] * particles.mass[i]
                          / math.sqrt(r2 + attractors.softening[c] ** 2))
    return potential


@kernel(inline="always", **LANE_FLAGS)
def spring_energy(springs, x):
    """U = sum 1/2 ks (|l| - r)^2 (J) of one system."""
    energy = 0.0
    for s in range(springs.ij.shape[0]):
        length2 = 0.0
        for k in range(x.shape[1]):
            length2 += (x[springs.ij[s, 0], k] - x[springs.ij[s, 1], k]) ** 2
        energy += 0.5 * springs.stiffness[s] * (math.sqrt(length2) - springs.rest_length[s]) ** 2
    return energy


@kernel(**LANE_FLAGS)
def energy(model, x, v, out):
    """Mechanical energy of one system (x, v (n, d)) into ``out`` (3,) J: kinetic
    KE = sum 1/2 m |v|^2, potential of the fields (gravity, attractors), spring potential."""
    kinetic = 0.0
    for i in range(v.shape[0]):
        for k in range(v.shape[1]):
            kinetic += 0.5 * model.particles.mass[i] * v[i, k] ** 2
    out[0] = kinetic
    out[1] = (gravity_potential(model.gravity, model.particles, x)
              + attractor_energy(model.attractors, model.particles, x))
    out[2] = spring_energy(model.springs, x)
