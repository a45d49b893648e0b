"""A scene of your own with a stock task: a 3-D rope on an inclined plane in a box, reached for.

    python examples/own_scene.py

Builds the scene with ``ModelBuilder``, wraps it in a :class:`~particle_gym.envs.Scene` (the
box the particles stay in), and gets a Gymnasium env of the stock ChainReach task on it: bring
the rope's last particle to a target drawn in the box.
"""

import gymnasium as gym

from particle_gym.envs import ParticleEnv, Scene
from particle_gym.physics import ModelBuilder
from particle_gym.tasks.reach import ChainReach


def rope_on_a_slope() -> Scene:
    b = ModelBuilder(dim=3)
    for i in range(6):  # a rope of 6 particles, 0.15 m apart, above the slope
        b.add_particle([0.15 * i - 0.4, 0.6, 0.0], mass=0.05)
    for i in range(5):
        b.add_spring(i, i + 1, stiffness=200.0, damping=0.5)
    b.add_gravity([0.0, -9.81, 0.0])
    b.add_drag(0.02)
    b.add_box(lower=[-1.0, 0.0, -1.0], upper=[1.0, 2.0, 1.0], restitution=0.5)
    b.add_wall(point=[0.0, 0.3, 0.0], normal=[0.3, 1.0, 0.0], restitution=0.2)  # the slope
    return Scene.from_model(b.finalize(), lower=[-1.0, 0.0, -1.0], upper=[1.0, 2.0, 1.0])


def make_env(**kwargs) -> gym.Env:
    return ParticleEnv(ChainReach, scene=rope_on_a_slope(), max_force=1.0, **kwargs)


if __name__ == "__main__":
    env = make_env()
    obs, info = env.reset(seed=0)
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    print(f"after 100 random steps: distance {info['distance']:.3f} m, reward {reward:.3f}")
