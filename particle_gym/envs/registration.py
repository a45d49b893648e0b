"""Gymnasium registry entries for the ``particle_gym/`` namespace."""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

# reward_threshold: the mean episode return a trained agent reached in the measured runs of
# docs/training.md (agents/train.py with its defaults), rounded down.
ENVS = {
    "particle_gym/ChainReach-v0": dict(
        entry_point="particle_gym.envs.chain:ChainReachEnv",
        vector_entry_point="particle_gym.envs.vector:ChainReachVectorEnv",
        max_episode_steps=200,
        # trained PPO seeds reached -10.7 .. -19.3 (success 99-100 %), random -250
        reward_threshold=-20.0,
    ),
    "particle_gym/ChainBounce-v0": dict(
        entry_point="particle_gym.envs.chain:ChainBounceEnv",
        vector_entry_point="particle_gym.envs.vector:ChainBounceVectorEnv",
        max_episode_steps=200,
        # trained PPO seeds reached 160 .. 168 (success 100 %), random -2
        reward_threshold=150.0,
    ),
}


def register_envs() -> None:
    for env_id, spec in ENVS.items():
        if env_id not in registry:
            register(id=env_id, **spec)
