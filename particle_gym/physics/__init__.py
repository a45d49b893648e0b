"""The particle-system core after Witkin's "Particle System Dynamics"."""

from particle_gym.physics.integrators import INTEGRATORS, IntegratorInfo
from particle_gym.physics.model import Model, ModelBuilder
from particle_gym.physics.system import ParticleSystem

__all__ = ["INTEGRATORS", "IntegratorInfo", "Model", "ModelBuilder", "ParticleSystem"]
