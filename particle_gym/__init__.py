"""particle_gym: Gymnasium environments on a compiled particle-system core.

``import particle_gym`` registers the ``particle_gym/`` ids with Gymnasium::

    import gymnasium as gym
    import particle_gym  # noqa: F401

    env = gym.make("particle_gym/ChainReach-v0")
    envs = gym.make_vec("particle_gym/ChainReach-v0", num_envs=256)
"""

from particle_gym.envs.registration import ENVS, register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["ENVS", "__version__", "register_envs"]
