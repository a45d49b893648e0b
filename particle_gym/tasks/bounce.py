"""ChainBounce: pump the chain's bounces off the floor until its centre of mass reaches a height."""

from __future__ import annotations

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
)
from particle_gym.physics.jit import LANE_FLAGS, PackedArgs, kernel, unpack


@dataclass(frozen=True)
class BounceParams(Params):
    # >= 1 mm keeps reward_height = apex / target_height <= box height / 1 mm <= 1e6
    target_height: float = arg(1.5, "m", "centre-of-mass height counted as success", low=1e-3,
                               high=1000.0, range_text="[0.001, box height]")
    start_height: float = arg(0.5, "m", "height the chain is dropped from", low=0.0,
                              high=1000.0, range_text="[0, box height]")
    ctrl_cost_weight: float = arg(0.01, "-", "weight of the control cost", low=0.0, high=1e3)


class BounceArrays(NamedTuple):
    """What the compiled scoring reads."""

    mass_fraction: np.ndarray  # (n,) m_i / sum m
    target_height: float  # m
    box_height: float  # m
    gravity: float  # m/s^2
    ctrl_cost_weight: float
    reached: np.ndarray  # (num_envs,) bool, the target height was reached this episode
    lower: np.ndarray  # (d,) m, the box's corners
    upper: np.ndarray  # (d,) m


class ChainBounce(ChainTask):
    """
    ## Description

    The chain of ChainReach (same physics, same box), but the control forces are too weak to
    lift it: by default ``max_force`` = 0.5 N on each 0.1 kg particle, half its weight.
    The chain starts falling from ``start_height``; the goal is to **pump its bounces off the
    floor** until its centre of mass reaches ``target_height``. Height can only be gained by
    bouncing: pushing along the velocity adds energy in every flight, the floor's restitution
    returns a fraction ``k_r^2`` of the impact energy, and with ``restitution = 0`` the task is
    impossible. The walls are what the task is about.

    ## Action Space

    As ChainReach: ``Box(-1, 1, (n_actuated * dim,), float32)``, force ``max_force * action`` N
    on each actuated particle; clipped to [-1, 1]; non-finite or wrong-shaped actions raise
    ``ValueError``.

    ## Observation Space

    ``Box(low, high, (2 n d + 3,), float64)``, finite bounds as in ChainReach:

    | index            | observation                              | unit |
    |------------------|------------------------------------------|------|
    | 0 .. n d - 1     | particle positions x, particle-major     | m    |
    | n d .. 2 n d - 1 | particle velocities v, particle-major    | m/s  |
    | 2 n d            | height of the centre of mass             | m    |
    | 2 n d + 1        | vertical velocity of the centre of mass  | m/s  |
    | 2 n d + 2        | target_height                            | m    |

    ## Rewards

    ``reward = reward_height + reward_ctrl`` with
    ``reward_height = min(apex, box_size[1]) / target_height``, where
    ``apex = y_com + max(v_com_y, 0)^2 / (2 gravity)`` is the height the centre of mass would reach
    in free flight (its mechanical energy, in metres), and
    ``reward_ctrl = -ctrl_cost_weight * sum(action**2)``. ``info`` holds ``height``,
    ``apex_height``, ``reward_height``, ``reward_ctrl``, ``is_success`` (the centre of mass has
    reached ``target_height`` at least once this episode), ``energy``, ``n_contacts``,
    ``n_impacts``, ``n_resting``, ``n_fixes``, ``diverged`` (as in ChainReach).

    ## Starting State

    The straight chain at height ``start_height`` with uniform position and velocity noise of
    half-width ``reset_noise_scale`` (m, m/s).

    ## Episode End

    Terminated only on divergence (as in ChainReach); success does not end the episode, the agent
    is rewarded for keeping the bounces high. Truncated after 200 steps.

    ## Arguments

    ``gym.make("particle_gym/ChainBounce-v0", **kwargs)``; the arguments of ChainReach without
    ``success_radius``, with ``restitution`` and ``max_force`` defaulting to 0.85 and 0.5 N:

    {arguments}

    ## Version History

    * v0: initial release.
    """

    Params = BounceParams
    defaults = {"restitution": 0.85, "max_force": 0.5}
    info = (("height", np.float64), ("apex_height", np.float64), ("reward_height", np.float64),
            ("reward_ctrl", np.float64))

    def __init__(self, params, scene, env, num_envs):
        super().__init__(params, scene, env, num_envs)
        box_height = float(scene.upper[1] - scene.lower[1])
        if not params.target_height <= box_height:
            raise InvalidArgumentError(f"target_height must be in [0.001, {box_height:g}] (the box "
                                       f"height), got {params.target_height!r}")
        if not params.start_height <= box_height:
            raise InvalidArgumentError(f"start_height must be in [0, {box_height:g}] (the box "
                                       f"height), got {params.start_height!r}")
        mass = scene.model.particles.mass
        self.arrays = BounceArrays(mass / mass.sum(), float(params.target_height), box_height,
                                   float(np.linalg.norm(scene.gravity)),
                                   float(params.ctrl_cost_weight),
                                   np.zeros(num_envs, dtype=np.bool_), scene.lower,
                                   scene.upper)

    @property
    def start_height(self) -> float:
        return self.params.start_height

    def reset_env(self, env, rng, options, x, v):
        super().reset_env(env, rng, options, x, v)
        self.arrays.reached[env] = False

    def observation_bounds(self):
        limit, h = self.speed_limit, self.arrays.box_height
        return np.array([0.0, -limit, 0.0]), np.array([h, limit, h])

    def com(self, x: np.ndarray) -> np.ndarray:
        """(d,) the centre of mass (m) of one env's positions x (n, d)."""
        return self.arrays.mass_fraction @ x

    def observe(self, batch):
        _observe(self.arrays, batch.system.x, batch.system.v, batch.obs)

    def scoring(self, batch):
        bundle = (self.arrays, batch.system.x, batch.system.v, batch.buffers, batch.obs, batch.out)
        return _score, (PackedArgs(bundle),)

    def draw(self, canvas, env):
        canvas.height_line(self.params.target_height)
        canvas.cross(self.com(canvas.positions))


@kernel
def _observe_env(task, e, x, v, obs):
    """Row e of the observation: x, v, then the centre of mass's height y (m) and vertical
    velocity v_y (m/s), and target_height; returns (y, v_y)."""
    snap_onto_box(e, x, task.lower, task.upper)
    j = observe_particles(e, x, v, obs)
    y = 0.0
    vy = 0.0
    for i in range(x.shape[1]):
        y += task.mass_fraction[i] * x[e, i, 1]
        vy += task.mass_fraction[i] * v[e, i, 1]
    obs[e, j] = y
    obs[e, j + 1] = vy
    obs[e, j + 2] = task.target_height
    return y, vy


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
    """reward = min(apex, box_height) / target_height - ctrl_cost_weight * sum(action**2), with
    apex = y + max(v_y, 0)^2 / (2 g) the height the centre of mass would reach in free flight;
    success once y >= target_height in the episode; terminated only when diverged."""
    for e in range(x.shape[0]):
        y, vy = _observe_env(task, e, x, v, obs)
        apex = y
        if task.gravity > 0.0:
            apex += max(vy, 0.0) ** 2 / (2.0 * task.gravity)
        apex = min(apex, task.box_height)
        reward_height = apex / task.target_height
        reward_ctrl = control_cost(e, step.clipped, task.ctrl_cost_weight)
        task.reached[e] = task.reached[e] or y >= task.target_height
        row = out[e]
        row.reward = reward_height + reward_ctrl
        row.terminated = step.diverged[e]
        row.height = y
        row.apex_height = apex
        row.reward_height = reward_height
        row.reward_ctrl = reward_ctrl
        record_common(e, step, out, task.reached[e])
