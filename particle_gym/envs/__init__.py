"""The envs: the Task interface (``task.py``), scenes (``scene.py``), the batch both env classes
view (``batch.py``), the compiled env step (``step.py``), the single env (``env.py``), the native
vector env (``vector.py``) and drawing (``rendering.py``)."""

from particle_gym.envs.env import ParticleEnv
from particle_gym.envs.params import EnvParams, InvalidArgumentError, arg
from particle_gym.envs.scene import ChainSceneParams, Scene, chain_scene
from particle_gym.envs.task import ChainTask, Task
from particle_gym.envs.vector import ParticleVectorEnv

__all__ = ["ChainSceneParams", "ChainTask", "EnvParams", "InvalidArgumentError", "ParticleEnv",
           "ParticleVectorEnv", "Scene", "Task", "arg", "chain_scene"]
