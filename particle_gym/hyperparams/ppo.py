"""The PPO hyperparameters as a module, for the zoo's ``-conf particle_gym.hyperparams.ppo``
(it reads the dict ``hyperparams``): the table of ``ppo.yml`` beside this module, as loaded."""

from particle_gym.hyperparams import path, read_table

hyperparams = read_table(path("ppo"))
