"""The chain environments: single envs (``chain.py``), native vector envs (``vector.py``)."""

from particle_gym.envs.batch import InvalidArgumentError
from particle_gym.envs.chain import ChainBounceEnv, ChainEnv, ChainReachEnv
from particle_gym.envs.vector import ChainBounceVectorEnv, ChainReachVectorEnv, ChainVectorEnv

__all__ = [
    "ChainBounceEnv",
    "ChainBounceVectorEnv",
    "ChainEnv",
    "ChainReachEnv",
    "ChainReachVectorEnv",
    "ChainVectorEnv",
    "InvalidArgumentError",
]
