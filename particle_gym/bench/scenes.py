"""The scenes of the work-precision report.

A :class:`Scene` is a model, an initial state, a piecewise-constant control (one force per
action, held for ``ctrl_dt``, as the envs apply it), a duration, and which particles are
*anchors*: pivots of 1e9 kg whose weight a control force cancels (the model has no pinned
particles). Anchors are left out of the energy: they do not move measurably (the chain's pull of
~10 N gives them 1e-8 m/s^2), but their m g y would swamp everything else.

Scenes (all 2-D, SI units):

* ``swing``: a 10-particle chain (a pivot and 9 links of 0.1 kg, rest length 0.1 m, ks = 1e3 N/m,
  no damping) released horizontal at rest, swinging down under gravity; 1 s.
* ``swing_stiff``: the same with ks = 1e5 N/m (omega_max = 2000 rad/s).
* ``damped_0.1``, ``damped_1``, ``damped_10``: the swing with spring damping
  kd = 2 zeta sqrt(ks m / 2) (the damping ratio zeta of one spring between two links).
* ``bounce``: a free 5-particle chain (0.1 kg, rest 0.2 m, ks = 100 N/m) thrown across a
  2 m x 2 m box with restitution 0.8 under gravity; 1.2 s, 10 wall impacts. (With ks = 1e3 the
  impacts ring the stiff links so much that a 1e-6 m change of the start moves the end by
  5e-4 m: the final error would measure that amplification, not the integrators. At 100 N/m the
  amplification is 28.)
* ``env_free``: ``env_default`` without its walls: the smooth part of the envs' dynamics.
* ``env_default``: the envs' default scene (ChainReach-v0's defaults: 4 particles of 0.1 kg,
  ks = 100 N/m, kd = 0.5 N s/m, rest 0.2 m, gravity 9.81, drag 0.05, the 2 m box, k_r = 0.8,
  ctrl_dt = 0.05 s) with random actions (seed 0) times max_force on every particle, started at
  mid-height (its 4 impacts are all bounces); 1 s.
* ``drag_floor``: the same chain lying straight on the floor at rest, its last particle pulled
  by a constant (0.4, 0.3) N (the vertical part below its weight m g = 0.981 N, and the springs
  horizontal: every particle stays in sliding contact with the floor), 1 s; it slides ~0.4 m and
  stays clear of the side walls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from particle_gym.physics import Model, ModelBuilder

ANCHOR_MASS = 1e9  # kg
CTRL_DT = 0.05  # s, the envs' default action period


@dataclass
class Scene:
    """One work-precision scene.

    Attributes:
        name: identifier used in tables and file names.
        title: one line for the report.
        model: the static model.
        x0, v0: (n, d) initial state, m and m/s.
        controls: (num_actions, n, d) control force per action, N.
        ctrl_dt: s per action.
        anchors: indices of pivot particles, left out of the energy.
        substeps: the substep counts per action to run (a sqrt(2)-spaced grid).
        size: m, a length scale: a particle farther than 100 sizes from the start has escaped.
    """

    name: str
    title: str
    model: Model
    x0: np.ndarray
    v0: np.ndarray
    controls: np.ndarray
    ctrl_dt: float
    anchors: tuple = ()
    substeps: list = field(default_factory=list)
    size: float = 1.0

    @property
    def num_actions(self) -> int:
        return self.controls.shape[0]

    @property
    def duration(self) -> float:
        return self.num_actions * self.ctrl_dt

    @property
    def has_walls(self) -> bool:
        return self.model.num_walls > 0

    def energy(self, x: np.ndarray, v: np.ndarray) -> float:
        """J: kinetic + gravitational + spring energy of the non-anchor particles (and every
        spring), at positions x and velocities v, each (n, d)."""
        m = self.model
        keep = np.ones(m.num_particles, dtype=bool)
        keep[list(self.anchors)] = False
        mass = m.particle_mass[keep]
        kinetic = 0.5 * float((mass[:, None] * v[keep] ** 2).sum())
        gravity = m.gravity_acceleration.sum(axis=0)
        potential = -float((mass[:, None] * x[keep] * gravity[None, :]).sum())
        i, j = m.spring_ij[:, 0], m.spring_ij[:, 1]
        length = np.linalg.norm(x[i] - x[j], axis=1)
        spring = 0.5 * float((m.spring_stiffness * (length - m.spring_rest_length) ** 2).sum())
        return kinetic + potential + spring

    def kinetic(self, v: np.ndarray) -> float:
        keep = np.ones(self.model.num_particles, dtype=bool)
        keep[list(self.anchors)] = False
        return 0.5 * float((self.model.particle_mass[keep, None] * v[keep] ** 2).sum())


def sqrt2_grid(low: int, high: int) -> list[int]:
    """Substep counts round(2^(k/2)) from ``low`` to ``high``, without repeats."""
    out = []
    k = 0
    while True:
        n = int(round(2.0 ** (k / 2.0)))
        if n > high:
            return out
        if n >= low and (not out or n != out[-1]):
            out.append(n)
        k += 1


def swing(stiffness: float = 1e3, zeta: float = 0.0, name: str = "swing",
          title: str = "10-particle chain swinging from a pivot", duration: float = 1.0) -> Scene:
    n, mass, rest, g = 10, 0.1, 0.1, 9.81
    damping = 2.0 * zeta * math.sqrt(stiffness * mass / 2.0)
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], ANCHOR_MASS)
    for i in range(1, n):
        b.add_particle([i * rest, 0.0], mass)
    for i in range(n - 1):
        b.add_spring(i, i + 1, stiffness=stiffness, damping=damping, rest_length=rest)
    b.add_gravity([0.0, -g])
    model = b.finalize()
    actions = int(round(duration / CTRL_DT))
    controls = np.zeros((actions, n, 2))
    controls[:, 0, 1] = ANCHOR_MASS * g  # the pivot floats
    return Scene(name, title, model, model.initial_position.copy(), np.zeros((n, 2)), controls,
                 CTRL_DT, anchors=(0,), size=1.0)


def bounce(duration: float = 1.2) -> Scene:
    n, mass, rest = 5, 0.1, 0.2
    b = ModelBuilder(dim=2)
    for i in range(n):
        b.add_particle([-0.6 + i * rest, 0.6 + 0.05 * i], mass)
    for i in range(n - 1):
        b.add_spring(i, i + 1, stiffness=100.0, damping=0.0, rest_length=rest)
    b.add_gravity([0.0, -9.81])
    b.add_box([-1.0, 0.0], [1.0, 2.0], restitution=0.8)
    model = b.finalize()
    v0 = np.tile([3.0, 4.0], (n, 1))
    v0[:, 1] += np.linspace(-0.5, 0.5, n)  # a spin, so the links stretch and turn
    actions = int(round(duration / CTRL_DT))
    title = f"5-particle chain (ks = 100 N/m) thrown across a 2 m box, k_r = 0.8, {duration:g} s"
    return Scene("bounce", title, model, model.initial_position.copy(), v0,
                 np.zeros((actions, n, 2)), CTRL_DT, size=2.0)


def _env_defaults():
    """The envs' default scene and shared arguments (those of ChainReach-v0)."""
    from particle_gym.envs import ChainSceneParams, EnvParams, chain_scene

    params = ChainSceneParams()
    return params, chain_scene(params), EnvParams()


def env_default(duration: float = 1.0, seed: int = 0, walls: bool = True) -> Scene:
    params, scene, env = _env_defaults()
    model = scene.model if walls else scene.model.without_walls()
    x0 = model.initial_position.copy()  # straight, centred, at mid-height of the box
    n, d = x0.shape
    rng = np.random.default_rng(seed)
    actions = int(round(duration / env.ctrl_dt))
    controls = env.max_force * rng.uniform(-1.0, 1.0, (actions, n, d))
    title = f"the envs' default chain (ChainReach-v0's defaults), random actions, {duration:g} s"
    if not walls:
        title = f"env_default without its walls (the smooth dynamics), {duration:g} s"
    return Scene("env_default" if walls else "env_free", title, model, x0, np.zeros((n, d)),
                 controls, env.ctrl_dt, size=float(max(params.box_size)))


DRAG_FORCE = (0.4, 0.3)  # N on the last particle of ``drag_floor``


def drag_floor(duration: float = 1.0) -> Scene:
    params, scene, env = _env_defaults()
    model = scene.model
    x0 = model.initial_position.copy()
    x0[:, 1] = 0.0  # on the floor (the box is [-w/2, w/2] x [0, h])
    n, d = x0.shape
    actions = int(round(duration / env.ctrl_dt))
    controls = np.zeros((actions, n, d))
    controls[:, -1, :2] = DRAG_FORCE
    title = (f"the envs' default chain lying on the floor, its last particle pulled by "
             f"{DRAG_FORCE} N: sliding contact, {duration:g} s")
    return Scene("drag_floor", title, model, x0, np.zeros((n, d)), controls, env.ctrl_dt,
                 size=float(max(params.box_size)))


def all_scenes(quick: bool = False) -> list[Scene]:
    """Every scene with its substep grid; ``quick``: four scenes, short, a coarse grid."""
    if quick:
        scenes = [swing(duration=0.2, title="10-particle chain swinging from a pivot, 0.2 s"),
                  bounce(duration=0.5), env_default(duration=0.3, walls=False),
                  env_default(duration=0.3)]
        for s in scenes:
            s.substeps = [2, 4, 8, 16]
        return scenes
    scenes = [
        swing(1e3, 0.0, "swing", "10-particle chain swinging from a pivot, ks = 1e3 N/m, 1 s"),
        swing(1e5, 0.0, "swing_stiff", "the same chain stiff, ks = 1e5 N/m"),
        swing(1e3, 0.1, "damped_0.1", "the swing with spring damping zeta = 0.1"),
        swing(1e3, 1.0, "damped_1", "the swing with spring damping zeta = 1"),
        swing(1e3, 10.0, "damped_10", "the swing with spring damping zeta = 10"),
        bounce(),
        env_default(walls=False),
        env_default(),
        drag_floor(),
    ]
    for s in scenes:
        s.substeps = sqrt2_grid(1, 4096 if s.name == "swing_stiff" else 2048)
        if s.name.startswith("env_") or s.name == "drag_floor":
            from particle_gym.envs import EnvParams

            # the envs' current default substeps too, for comparison
            s.substeps = sorted(set(s.substeps) | {EnvParams().substeps})
    return scenes
