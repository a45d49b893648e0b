"""Gymnasium registry entries for the ``particle_gym/`` namespace: one line per task.

``register_task`` registers a task for both ``gym.make`` (the single env, ``ParticleEnv``) and
``gym.make_vec`` (the native vector env, ``ParticleVectorEnv``), with the task's "module:Class"
path as the one keyword argument of the spec, so nothing is imported until an env is made.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

# the package's own ids and their registry entries (tasks registered by users are not added)
ENVS: dict[str, dict] = {}


def register_task(env_id: str, task: str, **spec) -> dict:
    """Register ``task`` ("module:Class") as ``env_id``; ``spec``: Gymnasium's ``register``
    arguments (``max_episode_steps``, ``reward_threshold``, ...). Returns the registry entry."""
    entry = dict(entry_point="particle_gym.envs.env:ParticleEnv",
                 vector_entry_point="particle_gym.envs.vector:ParticleVectorEnv",
                 kwargs={"task": task}, **spec)
    if env_id not in registry:
        register(id=env_id, **entry)
    return entry


def _register_own(env_id: str, task: str, **spec) -> None:
    ENVS[env_id] = register_task(env_id, task, **spec)


# reward_threshold: the mean episode return trained agents reached in the measured runs of
# docs/training.md (agents/train.py with its defaults), rounded down.
_register_own("particle_gym/ChainReach-v0", "particle_gym.tasks.reach:ChainReach",
               max_episode_steps=200, reward_threshold=-20.0)
_register_own("particle_gym/ChainBounce-v0", "particle_gym.tasks.bounce:ChainBounce",
               max_episode_steps=200, reward_threshold=150.0)
_register_own("particle_gym/ChainHold-v0", "particle_gym.tasks.hold:ChainHold",
               max_episode_steps=200)
