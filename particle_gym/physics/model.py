"""Static description of a particle system (``Model``) and the builder that validates it.

The split follows MuJoCo's ``mjModel``/``mjData`` and Warp's ``Model``/``State``: the ``Model``
holds masses, springs, walls and force parameters and is never mutated by a step; the dynamic
state (positions, velocities, time) lives in :class:`particle_gym.physics.system.ParticleSystem`
with a leading batch axis.

Each force in Witkin's handout is a *force object* that points at the particles it acts on and
adds its contribution into the force accumulator. Here every kind of force object is a row of a
small array: a scene with no drag has ``drag_coefficient.shape == (0,)`` and the compiled force
loop over drag objects runs zero times. What a scene does not need is never computed, and that is
decided here, once, not by tests in the inner loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from particle_gym.physics.validation import (
    check_finite_array,
    check_int,
    check_nonnegative,
    check_positive,
    check_real,
)


@dataclass(frozen=True, eq=False)
class Model:
    """Static description of a particle system; no step mutates it.

    ``n`` is the number of particles and ``d`` the spatial dimension (2 or 3). All units SI.

    Attributes:
        dim: d, spatial dimension.
        particle_mass: (n,) kg.
        particle_inv_mass: (n,) 1/kg.
        initial_position: (n, d) m, positions given to the builder.
        initial_velocity: (n, d) m/s.
        gravity: (n_gravity, d) m/s^2; each row is a field f_i = m_i G on every particle.
        drag_coefficient: (n_drag,) N s/m; each entry is a field f_i = -k_drag v_i.
        spring_ij: (n_springs, 2) int64 endpoint particle indices.
        spring_rest_length: (n_springs,) m.
        spring_stiffness: (n_springs,) N/m.
        spring_damping: (n_springs,) N s/m.
        attractor_center: (n_attractors, d) m.
        attractor_strength: (n_attractors,) m^3/s^2;
            f_i = -s m_i (x_i - c) / (|x_i - c|^2 + e^2)^1.5, s > 0 attracts, s < 0 repels.
        attractor_softening: (n_attractors,) m, e above (keeps the field finite at the centre).
        wind_base: (n_winds, d) N, constant part of a uniform time-dependent force.
        wind_amplitude: (n_winds, d) N; f_i = base + amplitude sin(omega t + phase).
        wind_angular_frequency: (n_winds,) rad/s.
        wind_phase: (n_winds,) rad.
        wall_point: (n_walls, d) m, a point P on each wall plane.
        wall_normal: (n_walls, d) unit normal N pointing into the allowed half-space.
        wall_restitution: (n_walls,) k_r in [0, 1].
        contact_epsilon: m, detection distance of the handout's ``(X - P) . N < eps`` test.
    """

    dim: int
    particle_mass: np.ndarray
    particle_inv_mass: np.ndarray
    initial_position: np.ndarray
    initial_velocity: np.ndarray
    gravity: np.ndarray
    drag_coefficient: np.ndarray
    spring_ij: np.ndarray
    spring_rest_length: np.ndarray
    spring_stiffness: np.ndarray
    spring_damping: np.ndarray
    attractor_center: np.ndarray
    attractor_strength: np.ndarray
    attractor_softening: np.ndarray
    wind_base: np.ndarray
    wind_amplitude: np.ndarray
    wind_angular_frequency: np.ndarray
    wind_phase: np.ndarray
    wall_point: np.ndarray
    wall_normal: np.ndarray
    wall_restitution: np.ndarray
    contact_epsilon: float

    def __post_init__(self):
        for value in self.__dict__.values():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)

    def __setstate__(self, state):
        # an unpickled model must stay read-only (and keep the kernels' compiled signature)
        self.__dict__.update(state)
        self.__post_init__()

    @property
    def num_particles(self) -> int:
        return self.particle_mass.shape[0]

    @property
    def num_springs(self) -> int:
        return self.spring_ij.shape[0]

    @property
    def num_walls(self) -> int:
        return self.wall_normal.shape[0]

    @property
    def kernel_arrays(self) -> tuple:
        """The arrays the compiled kernels read, as one tuple (``kernels.accumulate_forces``)."""
        return (
            self.particle_mass, self.particle_inv_mass, self.gravity, self.drag_coefficient,
            self.spring_ij, self.spring_rest_length, self.spring_stiffness, self.spring_damping,
            self.attractor_center, self.attractor_strength, self.attractor_softening,
            self.wind_base, self.wind_amplitude, self.wind_angular_frequency, self.wind_phase,
        )

    @property
    def wall_arrays(self) -> tuple:
        return (self.wall_point, self.wall_normal, self.wall_restitution, self.contact_epsilon)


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
        self.contact_epsilon = 0.0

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

    def set_contact_epsilon(self, epsilon: float) -> None:
        """Detection distance eps (m) of the handout's ``(X - P) . N < eps`` test."""
        self.contact_epsilon = check_nonnegative("contact_epsilon", epsilon)

    def finalize(self) -> Model:
        """Freeze what was added into an immutable :class:`Model`."""
        if not self._mass:
            raise ValueError("a model needs at least 1 particle, got 0")
        d = self.dim
        mass = np.array(self._mass)
        sp = self._springs

        def rows(items, width):
            return np.array(items, dtype=np.float64).reshape(len(items), width)

        return Model(
            dim=d,
            particle_mass=mass,
            particle_inv_mass=1.0 / mass,
            initial_position=np.array(self._x),
            initial_velocity=np.array(self._v),
            gravity=rows(self._gravity, d),
            drag_coefficient=np.array(self._drag, dtype=np.float64),
            spring_ij=np.array([s[:2] for s in sp], dtype=np.int64).reshape(len(sp), 2),
            spring_rest_length=np.array([s[2] for s in sp], dtype=np.float64),
            spring_stiffness=np.array([s[3] for s in sp], dtype=np.float64),
            spring_damping=np.array([s[4] for s in sp], dtype=np.float64),
            attractor_center=rows([a[0] for a in self._attractors], d),
            attractor_strength=np.array([a[1] for a in self._attractors], dtype=np.float64),
            attractor_softening=np.array([a[2] for a in self._attractors], dtype=np.float64),
            wind_base=rows([w[0] for w in self._winds], d),
            wind_amplitude=rows([w[1] for w in self._winds], d),
            wind_angular_frequency=np.array([w[2] for w in self._winds], dtype=np.float64),
            wind_phase=np.array([w[3] for w in self._winds], dtype=np.float64),
            wall_point=rows([w[0] for w in self._walls], d),
            wall_normal=rows([w[1] for w in self._walls], d),
            wall_restitution=np.array([w[2] for w in self._walls], dtype=np.float64),
            contact_epsilon=float(self.contact_epsilon),
        )
