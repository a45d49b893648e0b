"""A task of your own: keep the chain's centre of mass high ("Lift"), in one small module.

    python examples/own_task.py

What a task says (``particle_gym.envs.task``): its arguments, its info entries, its observation
beyond the particles' positions and velocities (here nothing), and a compiled scoring function
that writes observation, reward, termination and info for every env of the batch after a step.
Everything else (the chain scene, the physics, clipping, the divergence guard, the single and
vector envs, rendering, registration) comes with the package.
"""

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from particle_gym import register_task
from particle_gym.envs import ChainTask
from particle_gym.envs.params import Params, arg
from particle_gym.envs.task import control_cost, observe_particles, record_common
from particle_gym.physics.jit import LANE_FLAGS, kernel


@dataclass(frozen=True)
class LiftParams(Params):
    lift_height: float = arg(1.0, "m", "centre-of-mass height counted as success", low=0.0,
                             high=1000.0, low_open=True)
    ctrl_cost_weight: float = arg(0.05, "-", "weight of the control cost", low=0.0)


class Lift(ChainTask):
    """Lift the chain: reward = height of the centre of mass - ctrl_cost_weight * |action|^2.

    {arguments}
    """

    Params = LiftParams
    info = (("height", np.float64),)

    def observe(self, batch):
        _observe(batch.system.x, batch.system.v, batch.obs)

    def scoring(self, batch):
        p = self.params
        return _score, (batch.system.x, batch.system.v, batch.buffers, float(p.lift_height),
                        float(p.ctrl_cost_weight), batch.obs, batch.out)


@kernel(entry=True, **LANE_FLAGS)
def _observe(x, v, obs):
    for e in range(x.shape[0]):
        observe_particles(e, x, v, obs)


@kernel(entry=True, **LANE_FLAGS)
def _score(x, v, step, lift_height, ctrl_cost_weight, obs, out):
    for e in range(x.shape[0]):
        observe_particles(e, x, v, obs)
        height = 0.0
        for i in range(x.shape[1]):
            height += x[e, i, 1] / x.shape[1]  # equal masses: the mean height
        row = out[e]
        row.reward = height + control_cost(e, step.clipped, ctrl_cost_weight)
        row.terminated = step.diverged[e]
        row.height = height
        record_common(e, step, out, height >= lift_height)


register_task("examples/Lift-v0", "own_task:Lift", max_episode_steps=200)

if __name__ == "__main__":
    env = gym.make("examples/Lift-v0")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.ones(env.action_space.shape))
    print(f"one step up: height {info['height']:.3f} m, reward {reward:.3f}")
