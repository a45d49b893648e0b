"""Static description of a particle system (``Model``) and the builder that validates it.

The split follows MuJoCo's ``mjModel``/``mjData`` and Warp's ``Model``/``State``: the ``Model``
holds masses, springs, walls and force parameters and is never mutated by a step; the dynamic
state (positions, velocities, time) lives in :class:`particle_gym.physics.system.ParticleSystem`
with a leading batch axis.

The model is a tuple of named bundles, one per kind of object: ``model.particles.mass``,
``model.springs.stiffness``, ``model.walls.normal``. The compiled kernels take the whole model
and read the bundles by name. Each force in Witkin's handout is a *force object* that points at
the particles it acts on and adds its contribution into the force accumulator; here every kind of
force object is a bundle of arrays with one row per object. A kind the scene does not have is a
bundle of zero rows, and its loop runs zero times: what a scene does not need is never computed,
and that is decided here, once, not by tests in the inner loop. Every model therefore has the
same compiled type, so one compilation of an integrator serves every scene (a type per
combination of kinds would compile the whole step again for each; docs/benchmarks.md).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from particle_gym.physics.collisions import REST_SPEED
from particle_gym.physics.validation import (
    check_finite_array,
    check_int,
    check_nonnegative,
    check_positive,
    check_real,
)


class Particles(NamedTuple):
    """The n particles.

    Attributes:
        mass: (n,) kg.
        inv_mass: (n,) 1/kg.
        position: (n, d) m, the positions given to the builder (a starting configuration).
        velocity: (n, d) m/s, likewise.
    """

    mass: np.ndarray
    inv_mass: np.ndarray
    position: np.ndarray
    velocity: np.ndarray


class Gravity(NamedTuple):
    """Uniform fields f_i = m_i G on every particle.

    Attributes:
        acceleration: (n_gravity, d) m/s^2, one row G per field.
    """

    acceleration: np.ndarray


class Drag(NamedTuple):
    """Viscous drag fields f_i = -k_drag v_i on every particle.

    Attributes:
        coefficient: (n_drag,) N s/m.
    """

    coefficient: np.ndarray


class Springs(NamedTuple):
    """Damped springs (handout, "Damped spring").

    Attributes:
        ij: (n_springs, 2) int64 endpoint particle indices.
        rest_length: (n_springs,) m.
        stiffness: (n_springs,) N/m.
        damping: (n_springs,) N s/m.
    """

    ij: np.ndarray
    rest_length: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray


class Attractors(NamedTuple):
    """Point attractors (s > 0) or repellers (s < 0), position-dependent fields
    f_i = -s m_i (x_i - c) / (|x_i - c|^2 + e^2)^1.5.

    Attributes:
        center: (n_attractors, d) m, c.
        strength: (n_attractors,) m^3/s^2, s.
        softening: (n_attractors,) m, e (keeps the field finite at the centre).
    """

    center: np.ndarray
    strength: np.ndarray
    softening: np.ndarray


class Winds(NamedTuple):
    """Uniform time-dependent forces f_i = base + amplitude sin(omega t + phase), the same on
    every particle (not conservative: the envs count their work as a source of energy).

    Attributes:
        base: (n_winds, d) N.
        amplitude: (n_winds, d) N.
        angular_frequency: (n_winds,) rad/s, omega.
        phase: (n_winds,) rad.
    """

    base: np.ndarray
    amplitude: np.ndarray
    angular_frequency: np.ndarray
    phase: np.ndarray


class NoAttractors(Attractors):
    """The attractors of a model that has none: an :class:`Attractors` with zero rows whose
    type tells the compiler so; no attractor loop is compiled for it
    (``forces.attractor_forces``)."""

    __slots__ = ()


class Walls(NamedTuple):
    """Point-plane walls (handout, "Bouncing off the walls").

    Attributes:
        point: (n_walls, d) m, a point P on each plane.
        normal: (n_walls, d), unit normal N pointing into the allowed half-space.
        restitution: (n_walls,) k_r in [0, 1].
        rest_speed: m/s, the arrival speed at or below which a particle stops on a wall and
            stays there (resting contact) instead of bouncing (``physics/collisions.py``).
    """

    point: np.ndarray
    normal: np.ndarray
    restitution: np.ndarray
    rest_speed: float


class NoWalls(Walls):
    """The walls of a model that has none: a :class:`Walls` with zero rows whose type tells the
    compiler so; the walls' contact model (``physics/collisions.py``) is not compiled into the
    substep loop for it (``lanes.run_substeps``)."""

    __slots__ = ()


class Model(NamedTuple):
    """Static description of a particle system; no step mutates it (its arrays are read-only).

    ``n`` particles in d = 2 or 3 dimensions, SI units. A bundle has zero rows when the scene has
    no object of its kind; a model without attractors holds a :class:`NoAttractors` and one
    without walls a :class:`NoWalls`, so that their code is not compiled for it.
    """

    particles: Particles
    gravity: Gravity
    drag: Drag
    springs: Springs
    attractors: Attractors
    winds: Winds
    walls: Walls

    @property
    def dim(self) -> int:
        return int(self.particles.position.shape[1])

    @property
    def num_particles(self) -> int:
        return int(self.particles.mass.shape[0])

    @property
    def num_springs(self) -> int:
        return int(self.springs.ij.shape[0])

    @property
    def num_walls(self) -> int:
        return int(self.walls.normal.shape[0])

    def __reduce__(self):
        # an unpickled model is read-only too (and so keeps the kernels' compiled signature)
        return _rebuild_model, (tuple(self),)

    def without_walls(self) -> Model:
        """The same model with no walls."""
        d = self.dim
        return self._replace(walls=_bundle(NoWalls, np.zeros((0, d)), np.zeros((0, d)),
                                           np.zeros(0), self.walls.rest_speed))


def _rebuild_model(bundles) -> Model:
    return Model(*[type(b)(*[_frozen(a) if isinstance(a, np.ndarray) else a for a in b])
                   for b in bundles])


# The flat attribute names of the first version of the model (``model.spring_stiffness``), each
# the field of a bundle.
_FLAT_NAMES = {
    "particle_mass": ("particles", "mass"), "particle_inv_mass": ("particles", "inv_mass"),
    "initial_position": ("particles", "position"), "initial_velocity": ("particles", "velocity"),
    "gravity_acceleration": ("gravity", "acceleration"),
    "drag_coefficient": ("drag", "coefficient"), "spring_ij": ("springs", "ij"),
    "spring_rest_length": ("springs", "rest_length"),
    "spring_stiffness": ("springs", "stiffness"), "spring_damping": ("springs", "damping"),
    "attractor_center": ("attractors", "center"),
    "attractor_strength": ("attractors", "strength"),
    "attractor_softening": ("attractors", "softening"), "wind_base": ("winds", "base"),
    "wind_amplitude": ("winds", "amplitude"),
    "wind_angular_frequency": ("winds", "angular_frequency"), "wind_phase": ("winds", "phase"),
    "wall_point": ("walls", "point"), "wall_normal": ("walls", "normal"),
    "wall_restitution": ("walls", "restitution"),
    "wall_rest_speed": ("walls", "rest_speed"),
}


def _flat(bundle_name: str, field: str):
    def get(model: Model) -> np.ndarray:
        return getattr(getattr(model, bundle_name), field)

    get.__doc__ = f"``model.{bundle_name}.{field}``"
    return property(get)


for _name, (_bundle_name, _field) in _FLAT_NAMES.items():
    setattr(Model, _name, _flat(_bundle_name, _field))


def _bundle(cls, *fields):
    """A bundle of read-only copies of the array ``fields`` (other fields as they are)."""
    return cls(*[_frozen(f) if isinstance(f, np.ndarray) else f for f in fields])


class ModelBuilder:
    """Adds particles, springs, walls and forces, validates each once, then ``finalize()``.

    Example::

        b = ModelBuilder(dim=2)
        p0 = b.add_particle([0.0, 1.0], mass=0.1)
        p1 = b.add_particle([0.2, 1.0], mass=0.1)
        b.add_spring(p0, p1, stiffness=100.0, damping=0.5)   # rest length = current distance
        b.add_gravity([0.0, -9.81])
        b.add_box(lower=[-1.0, 0.0], upper=[1.0, 2.0], restitution=0.8)
        model = b.finalize()
    """

    def __init__(self, dim: int = 2):
        self.dim = check_int("dim", dim, 2, 3)
        self._mass: list[float] = []
        self._x: list[np.ndarray] = []
        self._v: list[np.ndarray] = []
        self._gravity: list[np.ndarray] = []
        self._drag: list[float] = []
        self._springs: list[tuple[int, int, float, float, float]] = []
        self._attractors: list[tuple[np.ndarray, float, float]] = []
        self._winds: list[tuple[np.ndarray, np.ndarray, float, float]] = []
        self._walls: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.rest_speed = REST_SPEED

    def _vector(self, name, value) -> np.ndarray:
        return check_finite_array(name, value, shape=(self.dim,))

    def add_particle(self, position, mass: float, velocity=None) -> int:
        """Add a particle at ``position`` (d,) m with ``mass`` kg; returns its index."""
        # validate everything before appending, so a rejected particle leaves no partial entry
        m = check_positive("mass", mass)
        x = self._vector("position", position)
        v = np.zeros(self.dim) if velocity is None else self._vector("velocity", velocity)
        self._mass.append(m)
        self._x.append(x)
        self._v.append(v)
        return len(self._mass) - 1

    def add_spring(self, i: int, j: int, stiffness: float, damping: float = 0.0,
                   rest_length: float | None = None) -> int:
        """Damped spring between any two particles ``i`` and ``j`` (handout, "Damped spring").

        ``rest_length`` defaults to the current distance between the two particles.
        """
        n = len(self._mass)
        if n < 2:
            raise ValueError("add_spring needs at least 2 particles; add particles first")
        i = check_int("spring endpoint i", i, 0, n - 1)
        j = check_int("spring endpoint j", j, 0, n - 1)
        if i == j:
            raise ValueError(f"spring endpoints must be two different particles, got i = j = {i}")
        ks = check_nonnegative("stiffness", stiffness)
        kd = check_nonnegative("damping", damping)
        if rest_length is None:
            rest_length = float(np.linalg.norm(self._x[i] - self._x[j]))
        r = check_positive("rest_length", rest_length)
        self._springs.append((i, j, r, ks, kd))
        return len(self._springs) - 1

    def add_gravity(self, acceleration) -> None:
        """Uniform gravity f = m G on every particle; ``acceleration`` G is (d,) m/s^2."""
        self._gravity.append(self._vector("gravity", acceleration))

    def add_drag(self, coefficient: float) -> None:
        """Viscous drag f = -k_drag v on every particle; ``coefficient`` k_drag in N s/m."""
        self._drag.append(check_nonnegative("drag", coefficient))

    def add_attractor(self, center, strength: float, softening: float = 0.05) -> None:
        """Point attractor (``strength`` > 0) or repeller (< 0): a position-dependent field.

        f_i = -strength m_i (x_i - c) / (|x_i - c|^2 + softening^2)^(3/2); strength in m^3/s^2.
        """
        c = self._vector("attractor center", center)
        s = check_real("attractor strength", strength)
        e = check_positive("attractor softening", softening)
        self._attractors.append((c, s, e))

    def add_wind(self, base, amplitude, frequency: float, phase: float = 0.0) -> None:
        """Uniform time-dependent force f(t) = base + amplitude sin(2 pi frequency t + phase).

        ``base`` and ``amplitude`` are (d,) N; ``frequency`` in Hz (>= 0); ``phase`` in rad.
        """
        b = self._vector("wind base", base)
        a = self._vector("wind amplitude", amplitude)
        f = check_nonnegative("wind frequency", frequency)
        p = check_real("wind phase", phase)
        self._winds.append((b, a, 2.0 * np.pi * f, p))

    def add_wall(self, point, normal, restitution: float) -> None:
        """Point-plane wall through ``point`` with ``normal`` pointing into the allowed side.

        The normal is normalised here; ``restitution`` k_r in [0, 1] scales the normal velocity
        on impact, V' = V_T - k_r V_N (handout, "Collision Response").
        """
        p = self._vector("wall point", point)
        n = self._vector("wall normal", normal)
        norm = float(np.linalg.norm(n))
        if not norm > 1e-12:
            raise ValueError(
                f"wall normal must be a non-zero vector (|normal| > 1e-12), got {normal!r}")
        kr = check_real("restitution", restitution, 0.0, 1.0)
        self._walls.append((p, n / norm, kr))

    def add_box(self, lower, upper, restitution: float) -> None:
        """Axis-aligned box of 2 d inward-facing walls between corners ``lower`` and ``upper``."""
        lo = self._vector("box lower", lower)
        hi = self._vector("box upper", upper)
        if not np.all(hi > lo):
            raise ValueError(
                f"box upper must exceed box lower on every axis, got lower={lo}, upper={hi}")
        for axis in range(self.dim):
            e = np.zeros(self.dim)
            e[axis] = 1.0
            self.add_wall(lo, e, restitution)
            self.add_wall(hi, -e, restitution)

    def set_rest_speed(self, speed: float) -> None:
        """The walls' rest speed (m/s, >= 0; default REST_SPEED): an arrival at most this fast
        ends in resting contact instead of a bounce."""
        self.rest_speed = check_nonnegative("rest_speed", speed)

    def finalize(self) -> Model:
        """Freeze what was added into an immutable :class:`Model`."""
        if not self._mass:
            raise ValueError("a model needs at least 1 particle, got 0")
        d = self.dim
        mass = np.array(self._mass)
        sp = self._springs

        def rows(items, width):
            return np.array(items, dtype=np.float64).reshape(len(items), width)

        def column(items, k):
            return np.array([item[k] for item in items], dtype=np.float64)

        return Model(
            particles=_bundle(Particles, mass, 1.0 / mass, np.array(self._x), np.array(self._v)),
            gravity=_bundle(Gravity, rows(self._gravity, d)),
            drag=_bundle(Drag, np.array(self._drag, dtype=np.float64)),
            springs=_bundle(
                Springs, np.array([s[:2] for s in sp], dtype=np.int64).reshape(len(sp), 2),
                column(sp, 2), column(sp, 3), column(sp, 4)),
            attractors=_bundle(Attractors if self._attractors else NoAttractors,
                               rows([a[0] for a in self._attractors], d),
                               column(self._attractors, 1), column(self._attractors, 2)),
            winds=_bundle(Winds, rows([w[0] for w in self._winds], d),
                          rows([w[1] for w in self._winds], d), column(self._winds, 2),
                          column(self._winds, 3)),
            walls=_bundle(Walls if self._walls else NoWalls, rows([w[0] for w in self._walls], d),
                          rows([w[1] for w in self._walls], d), column(self._walls, 2),
                          float(self.rest_speed)),
        )


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only C-contiguous copy of ``a`` (its dtype kept)."""
    a = np.ascontiguousarray(a).copy()
    a.setflags(write=False)
    return a
