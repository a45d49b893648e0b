"""The tasks, one module each: :mod:`~particle_gym.tasks.reach`, :mod:`~particle_gym.tasks.bounce`,
:mod:`~particle_gym.tasks.hold`. See :mod:`particle_gym.envs.task` for the interface."""
