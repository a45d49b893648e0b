"""ChainReach: bring the chain's tail to a target drawn in the box."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from particle_gym.envs.params import InvalidArgumentError, Params, arg
from particle_gym.envs.task import (
    ChainTask,
    control_cost,
    observe_particles,
    record_common,
    snap_onto_box,
    uniform_in,
)
from particle_gym.physics.jit import LANE_FLAGS, PackedArgs, kernel, unpack


@dataclass(frozen=True)
class ReachParams(Params):
    success_radius: float = arg(0.1, "m", "tail-to-target distance counted as success",
                                low=0.0, high=100.0, low_open=True)
    ctrl_cost_weight: float = arg(0.05, "-", "weight of the control cost", low=0.0, high=1e3)


class ReachArrays(NamedTuple):
    """What the compiled scoring reads: targets (num_envs, d) m, the two weights and the box's
    corners lower, upper (d,) m."""

    target: np.ndarray
    ctrl_cost_weight: float
    success_radius: float
    lower: np.ndarray
    upper: np.ndarray


class ChainReach(ChainTask):
    """
    ## Description

    A chain of ``n_particles`` point masses joined by damped springs between neighbours lies in
    a box under gravity (along -y) and viscous drag, and bounces off the box's walls with
    restitution. The agent pushes the actuated particles (all of them, or only the head,
    particle 0) with bounded forces; the goal is to bring the chain's **last particle** (the tail)
    within ``success_radius`` of a target drawn at reset inside the box.

    Physics: Witkin's particle-system model (``particle_gym.physics``): each ``step`` holds the
    control forces constant and advances ``ctrl_dt`` seconds in ``substeps`` substeps of the
    chosen ``integrator``, with point-plane collisions (``V' = V_T - k_r V_N`` plus a penetration
    fix) after every substep. The box spans ``[-w/2, w/2]`` on x, ``[0, h]`` on y (the floor is
    y = 0) and ``[-D/2, D/2]`` on z when ``dim=3``, with ``box_size = (w, h[, D])``.

    ## Action Space

    ``Box(-1, 1, (n_actuated * dim,), float32)``, with n_actuated = ``n_particles`` for
    ``actuated="all"`` and 1 for ``"head"``. Entry ``i * dim + k`` is the force on actuated
    particle i along axis k in units of ``max_force``: the force is ``max_force * action`` N, so
    a zero action applies no force. Actions outside [-1, 1] are clipped; a non-finite action or one
    of the wrong shape raises ``ValueError``.

    ## Observation Space

    ``Box(low, high, (2 n d + 2 d,), float64)``; n = ``n_particles``, d = ``dim``. The bounds are
    finite and hold: positions lie in the box (collisions put them back), speeds stay below the
    divergence speed limit ``env.unwrapped.batch.speed_limit`` (m/s; a faster state is never
    returned, see Episode End).

    | index                    | observation                                  | unit |
    |--------------------------|----------------------------------------------|------|
    | 0 .. n d - 1             | particle positions x, particle-major         | m    |
    | n d .. 2 n d - 1         | particle velocities v, particle-major        | m/s  |
    | 2 n d .. 2 n d + d - 1   | target position                              | m    |
    | 2 n d + d .. 2 n d + 2d-1| target - tail position                       | m    |

    ## Rewards

    ``reward = reward_distance + reward_ctrl`` with
    ``reward_distance = -|x_tail - target|`` (m) and
    ``reward_ctrl = -ctrl_cost_weight * sum(action**2)`` (action after clipping).
    ``info`` holds ``distance``, ``reward_distance``, ``reward_ctrl``, ``is_success``
    (distance < ``success_radius``), and, for every task, ``energy`` (J: kinetic +
    gravitational + spring), ``n_contacts`` (wall contacts during the step, summed over
    substeps: ``n_impacts`` impacts plus ``n_resting`` resting contacts, see below),
    ``n_fixes`` and ``diverged``.

    An *impact* is a particle reaching a wall faster than the walls' ``rest_speed`` (1 m/s): it
    bounces, V' = V_T - k_r V_N, at the located time of the impact. A *resting contact* is a
    particle the wall holds: one that arrived slower stays on the plane while the forces press
    it onto it (it slides freely: there is no friction) and leaves when they pull it off
    (``physics/collisions.py``). Each held particle counts one resting contact per substep, so a
    chain lying still on the floor makes only resting contacts, one per particle per substep.
    ``n_fixes`` counts the particles the walls' last line of defence moved back from behind a
    wall, where an impact could not be located exactly: past the cap of located impacts per
    substep (``MAX_EVENTS_PER_SUBSTEP``); 0 in ordinary play.

    ## Starting State

    The chain lies straight along x, centred on x = 0, at height 0.1 m, and every position and
    velocity coordinate gets uniform noise in ``[-reset_noise_scale, reset_noise_scale]`` (m,
    m/s); positions are clipped into the box. The target is uniform in the box shrunk by 10 % of
    its size on each side, or ``reset(options={"target": ...})`` sets it.

    ## Episode End

    Terminated when the tail is within ``success_radius`` of the target (success), or when the
    numerics diverge: a non-finite state or a particle speed beyond a bound derived from the
    forces (10 times the speed a particle gains crossing the box diagonal under gravity,
    ``max_force`` and a spring stretched across the box), or an energy far beyond what the
    control can have supplied. A diverged step returns the state before the step (finite),
    ``info["diverged"] = True`` and ``terminated = True``. Truncated after 200 steps (the
    registered ``max_episode_steps``; 10 s with the default ``ctrl_dt``).

    ## Arguments

    ``gym.make("particle_gym/ChainReach-v0", **kwargs)``; an unknown or out-of-range argument
    raises ``ValueError`` naming it, its valid range and the value.

    {arguments}

    The defaults: a 0.6 m chain of four 0.1 kg particles, all actuated with up to 1.5 N (1.5 times a
    particle's 0.98 N weight: the agent can lift the chain, but a random policy does not reach the
    target by chance), in a 2 m x 2 m box. The springs' fastest mode has
    omega <= sqrt(4 k_s/m) = 63 rad/s, so RK4 at h = ctrl_dt/substeps = 6.25 ms runs at
    h omega = 0.39, inside its 2.83 stability limit; the work-precision report
    (``docs/accuracy.md``) picks rk4 x 8 as the cheapest setting with a position error below 1e-3 m
    after 1 s of the chain under random actions, bouncing off the walls. ``substeps="auto"`` takes the fewest substeps that keep the
    integrator stable on the scene (a Gershgorin bound on the spring graph's stiffest frequency and
    damping; ``particle_gym.physics.substeps``); the value in use is ``env.unwrapped.batch.substeps``
    and ``info["substeps"]`` at reset.

    ``parallel`` matters for ``gym.make_vec``: ``"auto"`` steps a batch of at least 64 envs in two
    or more blocks (65 envs and up; 64 for implicit_euler, one env per block) with numba's
    threads; ``False`` keeps it on one thread, the better choice on a machine whose cores are busy
    with other work (a 2-thread step waits for the slower thread; ``docs/benchmarks.md``,
    section 2). Results are the same either way.

    ## Version History

    * v0: initial release.
    """

    Params = ReachParams
    info = (("distance", np.float64), ("reward_distance", np.float64),
            ("reward_ctrl", np.float64))
    options = ("target",)

    def __init__(self, params, scene, env, num_envs):
        super().__init__(params, scene, env, num_envs)
        self.target = np.zeros((num_envs, scene.dim))
        margin = 0.1 * (scene.upper - scene.lower)
        self.target_low = scene.lower + margin
        self.target_high = scene.upper - margin

    def check_options(self, options):
        super().check_options(options)
        if options and "target" in options:
            d = self.scene.dim
            try:
                target = np.asarray(options["target"], dtype=np.float64)
            except (TypeError, ValueError):
                target = np.full(d + 1, np.nan)  # refused below
            if target.shape != (d,) or not np.isfinite(target).all():
                raise InvalidArgumentError(f"options['target'] must be {d} finite numbers (m), "
                                           f"got {options['target']!r}")
            lo, hi = self.scene.lower, self.scene.upper
            if np.any(target < lo) or np.any(target > hi):
                raise InvalidArgumentError(f"options['target'] must lie inside the box "
                                           f"[{lo}, {hi}] m, got {target}")

    def reset_env(self, env, rng, options, x, v):
        super().reset_env(env, rng, options, x, v)
        # the draw happens even when a target is given, so the random stream stays in step
        target = uniform_in(rng, self.target_low, self.target_high)
        if options and "target" in options:
            target = np.asarray(options["target"], dtype=np.float64)
        self.target[env] = target

    def observation_bounds(self):
        size = self.scene.upper - self.scene.lower
        return (np.concatenate([self.scene.lower, -size]),
                np.concatenate([self.scene.upper, size]))

    def _arrays(self):
        p = self.params
        return ReachArrays(self.target, float(p.ctrl_cost_weight), float(p.success_radius),
                           self.scene.lower, self.scene.upper)

    def observe(self, batch):
        _observe(self._arrays(), batch.system.x, batch.system.v, batch.obs)

    def scoring(self, batch):
        bundle = (self._arrays(), batch.system.x, batch.system.v, batch.buffers, batch.obs,
                  batch.out)
        return _score, (PackedArgs(bundle),)

    def draw(self, canvas, env):
        canvas.target(self.target[env], self.params.success_radius)


@kernel
def _observe_env(task, e, x, v, obs) -> float:
    """Row e of the observation: x, v, target, target - x_tail; returns the tail-to-target
    distance |target - x_tail| (m)."""
    d = x.shape[2]
    snap_onto_box(e, x, task.lower, task.upper)
    j = observe_particles(e, x, v, obs)
    distance2 = 0.0
    for k in range(d):
        offset = task.target[e, k] - x[e, x.shape[1] - 1, k]
        obs[e, j + k] = task.target[e, k]
        obs[e, j + d + k] = offset
        distance2 += offset * offset
    return math.sqrt(distance2)


@kernel(entry=True, **LANE_FLAGS)
def _observe(task, x, v, obs):
    for e in range(x.shape[0]):
        _observe_env(task, e, x, v, obs)


@kernel(entry=True, **LANE_FLAGS)
def _score(packed):
    """The scoring entry point: :func:`_score_envs` on the bundle (task, x, v, step, obs, out)
    of ``packed``, a ``jit.PackedArgs`` (unboxed once, when the batch binds it); the body is
    inlined here by LLVM (``forceinline``), as the env step's is."""
    _score_envs(*unpack(packed))


@kernel(forceinline=True, **LANE_FLAGS)
def _score_envs(task, x, v, step, obs, out):
    """reward = -distance - ctrl_cost_weight * sum(action**2); success (and terminated) when
    distance < success_radius; terminated also when diverged."""
    for e in range(x.shape[0]):
        distance = _observe_env(task, e, x, v, obs)
        reward_ctrl = control_cost(e, step.clipped, task.ctrl_cost_weight)
        success = distance < task.success_radius
        row = out[e]
        row.reward = -distance + reward_ctrl
        row.terminated = success or step.diverged[e]
        row.distance = distance
        row.reward_distance = -distance
        row.reward_ctrl = reward_ctrl
        record_common(e, step, out, success)
