"""particle_gym: Gymnasium environments on a compiled particle-system core.

``import particle_gym`` registers the ``particle_gym/`` ids with Gymnasium::

    import gymnasium as gym
    import particle_gym  # noqa: F401

    env = gym.make("particle_gym/ChainReach-v0")
    envs = gym.make_vec("particle_gym/ChainReach-v0", num_envs=256)

In a process that does not import the package (a subprocess worker, a Ray env runner), the
``"particle_gym:particle_gym/ChainReach-v0"`` form of an id makes Gymnasium import it.
"""

from particle_gym.registration import ENVS, register_task

__version__ = "0.2.0"

__all__ = ["ENVS", "__version__", "register_task"]
