"""Scenes: what is simulated, apart from what the agent is asked to do with it (the task).

A :class:`Scene` is a :class:`~particle_gym.physics.Model` plus what an env needs to know about
it: the region the particles stay in (for observation bounds and for drawing), which particles
the agent may push, a length for drawing, and where the particles start. The package's scene is
the chain in a box (:func:`chain_scene`, from :class:`ChainSceneParams`); any model built with
:class:`~particle_gym.physics.ModelBuilder` can be one (:meth:`Scene.from_model`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from particle_gym.envs.params import InvalidArgumentError, Params, arg, real
from particle_gym.physics import Model, ModelBuilder
from particle_gym.physics.collisions import REST_SPEED


@dataclass(frozen=True, eq=False)
class Scene:
    """A model and what an env needs to know about it.

    Attributes:
        model: the physics.
        lower, upper: (d,) m, corners of the box the particles stay in (the walls keep them
            there; the observation bounds and the renderer's frame come from it).
        actuated: (n_actuated,) int64 indices of the particles the agent pushes, in action order.
        particle_size: m, a length the renderer scales the particles by (a spring's rest
            length for the chain).
        name: shown in the window title.
        chain: True for the package's chain (a straight chain along x, which the chain tasks
            lay at their own start height); a scene of your own starts where its builder put
            the particles.
    """

    model: Model
    lower: np.ndarray
    upper: np.ndarray
    actuated: np.ndarray
    particle_size: float
    name: str = "scene"
    chain: bool = False

    @property
    def dim(self) -> int:
        return self.model.dim

    @property
    def num_particles(self) -> int:
        return self.model.num_particles

    @property
    def diagonal(self) -> float:
        """m, the length of the box's diagonal."""
        return float(np.linalg.norm(self.upper - self.lower))

    @property
    def gravity(self) -> np.ndarray:
        """(d,) m/s^2, the scene's total gravity (zeros without gravity)."""
        return self.model.gravity.acceleration.sum(axis=0)

    @classmethod
    def from_model(cls, model: Model, lower, upper, actuated="all",
                   particle_size: float | None = None, name: str = "scene") -> Scene:
        """A scene of ``model`` whose particles stay in the box [lower, upper] (m), e.g. because
        its walls enclose it. ``actuated``: "all", "head" (particle 0) or a sequence of particle
        indices. ``particle_size`` (m) defaults to a tenth of the box's smallest side."""
        d = model.dim
        lo = np.asarray(lower, dtype=np.float64)
        hi = np.asarray(upper, dtype=np.float64)
        if lo.shape != (d,) or hi.shape != (d,) or not np.all(np.isfinite(lo)) or not np.all(
                np.isfinite(hi)) or not np.all(hi > lo):
            raise InvalidArgumentError(f"lower and upper must be {d} finite numbers (m) with "
                                       f"upper > lower, got lower={lower!r}, upper={upper!r}")
        n = model.num_particles
        if isinstance(actuated, str):
            if actuated not in ("all", "head"):
                raise InvalidArgumentError(
                    f"actuated must be 'all', 'head' or particle indices, got {actuated!r}")
            index = np.arange(n if actuated == "all" else 1)
        else:
            index = np.asarray(actuated)
            if (index.ndim != 1 or index.size == 0 or index.dtype.kind not in "iu"
                    or index.min() < 0 or index.max() >= n
                    or len(set(index.tolist())) != index.size):
                raise InvalidArgumentError(f"actuated must be distinct particle indices in "
                                           f"[0, {n - 1}], got {actuated!r}")
        size = 0.1 * float((hi - lo).min()) if particle_size is None else real(
            "particle_size", particle_size, 0.0, low_open=True)
        return cls(model, lo, hi, index.astype(np.int64), size, name)


def _box_size(name, value, params):
    dim = params.dim if isinstance(params.dim, int) else 2
    sizes = (value,) * dim if np.isscalar(value) and not isinstance(value, str) else value
    try:
        sizes = tuple(sizes)
    except TypeError:
        sizes = None
    if sizes is None or len(sizes) != dim:
        raise InvalidArgumentError(f"{name} must be one length or {dim} lengths (m) in "
                                   f"(0, 1000], got {value!r}")
    try:
        return tuple(real(name, s, 0.0, 1000.0, low_open=True) for s in sizes)
    except InvalidArgumentError:
        raise InvalidArgumentError(f"{name} must be one length or {dim} finite lengths (m) in "
                                   f"(0, 1000], got {value!r}") from None


@dataclass(frozen=True)
class ChainSceneParams(Params):
    """The chain in a box: particles 0..n-1 joined by damped springs between neighbours, gravity
    along -y, viscous drag, and the 2 d walls of the box ``[-w/2, w/2] x [0, h]``
    (x ``[-D/2, D/2]``)."""

    n_particles: int = arg(4, "-", "particles in the chain", low=2, high=1000)
    dim: int = arg(2, "-", "spatial dimension", low=2, high=3)
    particle_mass: float = arg(0.1, "kg", "mass of each particle", low=1e-3, high=1e3)
    spring_stiffness: float = arg(100.0, "N/m", "stiffness k_s of each neighbour spring",
                                  low=0.0, high=1e8)
    spring_damping: float = arg(0.5, "N s/m", "damping k_d of each spring", low=0.0, high=1e8)
    rest_length: float = arg(0.2, "m", "rest length of each spring", low=0.0, high=100.0,
                             low_open=True)
    gravity: float = arg(9.81, "m/s^2", "gravitational acceleration along -y", low=0.0,
                         high=100.0)
    drag: float = arg(0.05, "N s/m", "viscous drag coefficient k_drag, f = -k_drag v", low=0.0,
                      high=1e3)
    restitution: float = arg(0.8, "-", "coefficient of restitution k_r of the walls", low=0.0,
                             high=1.0)
    rest_speed: float = arg(REST_SPEED, "m/s", "arrival speed at or below which a particle stops "
                            "on a wall and rests there instead of bouncing (0: every arrival "
                            "bounces)", low=0.0, high=1000.0)
    actuated: str = arg("all", "-", "\"all\" particles pushed, or \"head\" (particle 0 only)",
                        choices=("all", "head"), type_name="str")
    box_size: float | tuple = arg(2.0, "m", "box extent per axis (w, h) or (w, h, D); one "
                                  "float: a square or cube", check=_box_size,
                                  type_name="float or tuple", range_text="(0, 1000] each")

    def validate(self):
        chain_length = (self.n_particles - 1) * self.rest_length
        if chain_length >= self.box_size[0]:
            raise InvalidArgumentError(
                f"rest_length * (n_particles - 1) must be < box_size[0] = {self.box_size[0]:g} m "
                f"so the chain starts straight inside the box, got rest_length="
                f"{self.rest_length!r}, n_particles={self.n_particles!r}: {chain_length:g} m")


def chain_scene(params: ChainSceneParams, extra=None, name: str = "chain") -> Scene:
    """The chain of ``params``, straight along x, centred on x = 0 at mid-height of the box.
    ``extra(builder)``, if given, adds more to the :class:`~particle_gym.physics.ModelBuilder`
    (a wind, a wall) before it is finalised."""
    p = params
    d = p.dim
    half = np.array(p.box_size) / 2.0
    lower, upper = -half, half.copy()
    lower[1] = 0.0
    upper[1] = p.box_size[1]
    b = ModelBuilder(dim=d)
    x_start = (np.arange(p.n_particles) - (p.n_particles - 1) / 2.0) * p.rest_length
    for xi in x_start:
        pos = np.zeros(d)
        pos[0] = xi
        pos[1] = p.box_size[1] / 2.0
        b.add_particle(pos, mass=p.particle_mass)
    for i in range(p.n_particles - 1):
        b.add_spring(i, i + 1, p.spring_stiffness, p.spring_damping, p.rest_length)
    if p.gravity > 0:
        g = np.zeros(d)
        g[1] = -p.gravity
        b.add_gravity(g)
    if p.drag > 0:
        b.add_drag(p.drag)
    b.add_box(lower, upper, p.restitution)
    b.set_rest_speed(p.rest_speed)
    if extra is not None:
        extra(b)
    scene = Scene.from_model(b.finalize(), lower, upper, p.actuated,
                             particle_size=p.rest_length, name=name)
    return dataclasses.replace(scene, chain=True)
