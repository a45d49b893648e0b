"""ChainHold: hold the chain's tail at a target while a gusting wind pushes the chain."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from particle_gym.envs.params import Params, arg
from particle_gym.envs.scene import ChainSceneParams, Scene, chain_scene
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
class WindyChainParams(ChainSceneParams):
    wind_force: float = arg(0.6, "N", "amplitude of the gusts on every particle, along x",
                            low=0.0, high=100.0)
    # at least one gust per 1000 s: the start time is drawn over a period, which must be finite
    wind_frequency: float = arg(0.4, "Hz", "frequency of the gusts", low=1e-3, high=10.0)


def windy_chain_scene(params: WindyChainParams) -> Scene:
    """The chain scene plus a uniform wind f(t) = wind_force sin(2 pi wind_frequency t) along x
    on every particle (the model's time-dependent force)."""
    gust = np.zeros(params.dim)
    gust[0] = params.wind_force
    return chain_scene(params, extra=lambda b: b.add_wind(np.zeros(params.dim), gust,
                                                          params.wind_frequency),
                       name="windy chain")


@dataclass(frozen=True)
class HoldParams(Params):
    success_radius: float = arg(0.1, "m", "tail-to-target distance counted as holding",
                                low=0.0, high=100.0, low_open=True)
    ctrl_cost_weight: float = arg(0.05, "-", "weight of the control cost", low=0.0, high=1e3)


class HoldArrays(NamedTuple):
    """What the compiled scoring reads."""

    target: np.ndarray  # (num_envs, d) m
    ctrl_cost_weight: float
    success_radius: float
    wind: np.ndarray  # (d,) N, the gusts' amplitude vector
    omega: float  # rad/s
    t: np.ndarray  # (num_envs,) s, the envs' times (the system's array)
    lower: np.ndarray  # (d,) m, the box's corners
    upper: np.ndarray  # (d,) m


class ChainHold(ChainTask):
    """
    ## Description

    The chain of ChainReach in its box, with a gusting wind: every particle is pushed along x by
    ``wind_force * sin(2 pi wind_frequency t)`` N, a time-dependent force of the physics core
    (``ModelBuilder.add_wind``). The agent must bring the chain's tail to a target near the
    middle of the box and **keep it there** against the gusts for the whole episode. The wind's
    phase at reset is random (each episode starts at a random time of the gust cycle), and the
    current wind force is part of the observation.

    ## Action Space

    As ChainReach: ``Box(-1, 1, (n_actuated * dim,), float32)``, force ``max_force * action`` N
    on each actuated particle; clipped to [-1, 1]; non-finite or wrong-shaped actions raise
    ``ValueError``.

    ## Observation Space

    ``Box(low, high, (2 n d + 2 d + 1,), float64)``, finite bounds as in ChainReach:

    | index                     | observation                               | unit |
    |---------------------------|-------------------------------------------|------|
    | 0 .. 2 n d - 1            | positions, then velocities, particle-major | m, m/s |
    | 2 n d .. 2 n d + d - 1    | target position                           | m    |
    | 2 n d + d .. 2 n d + 2d-1 | target - tail position                    | m    |
    | 2 n d + 2 d               | the wind force on each particle now, on x | N    |

    ## Rewards

    ``reward = reward_distance + reward_ctrl`` with ``reward_distance = -|x_tail - target|`` (m)
    and ``reward_ctrl = -ctrl_cost_weight * sum(action**2)``. ``info`` holds ``distance``,
    ``reward_distance``, ``reward_ctrl``, ``wind`` (the wind force along x, N), ``is_success``
    (the tail is within ``success_radius`` of the target now), ``energy``, ``n_contacts``,
    ``n_impacts``, ``n_resting``, ``n_fixes``, ``diverged`` (as in ChainReach).

    ## Starting State

    As ChainReach (the straight chain at 0.1 m with uniform noise of half-width
    ``reset_noise_scale``), at a time drawn uniformly over one gust period. The target is
    uniform in the middle of the box: x in [-w/4, w/4], y in [h/2, 3h/4].

    ## Episode End

    Terminated only on divergence: holding is the task, so reaching the target does not end the
    episode. The divergence guard counts the wind's work as a source of energy, as it counts
    the control's. Truncated after 200 steps.

    ## Arguments

    ``gym.make("particle_gym/ChainHold-v0", **kwargs)``; the chain arguments and two for the
    wind:

    {arguments}

    ## Version History

    * v0: initial release.
    """

    Params = HoldParams
    scene_params = WindyChainParams
    scene = staticmethod(windy_chain_scene)
    info = (("distance", np.float64), ("reward_distance", np.float64),
            ("reward_ctrl", np.float64), ("wind", np.float64))

    def __init__(self, params, scene, env, num_envs):
        super().__init__(params, scene, env, num_envs)
        size = scene.upper - scene.lower
        self.target_low = scene.lower + size * np.r_[0.25, 0.5, [0.25] * (scene.dim - 2)]
        self.target_high = scene.lower + size * np.r_[0.75, 0.75, [0.75] * (scene.dim - 2)]
        winds = scene.model.winds
        self.period = 2.0 * math.pi / float(winds.angular_frequency[0])
        self.target = np.zeros((num_envs, scene.dim))
        self._wind = np.ascontiguousarray(winds.amplitude[0])
        self._omega = float(winds.angular_frequency[0])

    def reset_env(self, env, rng, options, x, v):
        super().reset_env(env, rng, options, x, v)
        self.target[env] = uniform_in(rng, self.target_low, self.target_high)

    def start_time(self, env, rng) -> float:
        return float(rng.uniform(0.0, self.period))

    def observation_bounds(self):
        size = self.scene.upper - self.scene.lower
        wind = max(abs(float(self._wind[0])), 1e-9)  # a bound, also without wind
        return (np.concatenate([self.scene.lower, -size, [-wind]]),
                np.concatenate([self.scene.upper, size, [wind]]))

    def _arrays(self, batch):
        p = self.params
        return HoldArrays(self.target, float(p.ctrl_cost_weight), float(p.success_radius),
                          self._wind, self._omega, batch.system.t, self.scene.lower,
                          self.scene.upper)

    def observe(self, batch):
        _observe(self._arrays(batch), batch.system.x, batch.system.v, batch.obs)

    def scoring(self, batch):
        bundle = (self._arrays(batch), batch.system.x, batch.system.v, batch.buffers, batch.obs,
                  batch.out)
        return _score, (PackedArgs(bundle),)

    def draw(self, canvas, env):
        canvas.target(self.target[env], self.params.success_radius)


@kernel
def _observe_env(task, e, x, v, obs):
    """Row e of the observation; returns (distance (m), wind force along x (N))."""
    d = x.shape[2]
    snap_onto_box(e, x, task.lower, task.upper)
    j = observe_particles(e, x, v, obs)
    distance2 = 0.0
    gust = math.sin(task.omega * task.t[e])
    for k in range(d):
        offset = task.target[e, k] - x[e, x.shape[1] - 1, k]
        obs[e, j + k] = task.target[e, k]
        obs[e, j + d + k] = offset
        distance2 += offset * offset
    obs[e, j + 2 * d] = task.wind[0] * gust
    return math.sqrt(distance2), task.wind[0] * gust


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
    """reward = -distance - ctrl_cost_weight * sum(action**2); success while distance <
    success_radius; terminated only when diverged."""
    for e in range(x.shape[0]):
        distance, wind = _observe_env(task, e, x, v, obs)
        reward_ctrl = control_cost(e, step.clipped, task.ctrl_cost_weight)
        row = out[e]
        row.reward = -distance + reward_ctrl
        row.terminated = step.diverged[e]
        row.distance = distance
        row.reward_distance = -distance
        row.reward_ctrl = reward_ctrl
        row.wind = wind
        record_common(e, step, out, distance < task.success_radius)
