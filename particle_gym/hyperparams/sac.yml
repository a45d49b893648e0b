# SAC hyperparameters of the particle_gym tasks, in rl-baselines3-zoo's format. Read as they are
# by agents/train.py and by
#   python -m rl_zoo3.train --algo sac --env particle_gym/ChainReach-v0 \
#       --gym-packages particle_gym -conf particle_gym/hyperparams/sac.yml
# particle_gym/hyperparams/__init__.py describes the format (and what train.py accepts).
#
# `default` is the entry for an env id that has none of its own (a new task): both the zoo and
# train.py fall back to it. With n_envs > 1, train_freq counts vectorised steps: each call
# collects n_envs transitions, then runs gradient_steps updates.

default: &chain-defaults
  n_timesteps: !!float 5e4
  n_envs: 4
  policy: MlpPolicy
  # VecNormalize on observations only
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  learning_rate: !!float 1e-3
  buffer_size: 300000
  learning_starts: 5000
  batch_size: 256
  tau: 0.02
  gamma: 0.98
  train_freq: 1
  gradient_steps: 2
  ent_coef: auto
  policy_kwargs: "dict(net_arch=[256, 256])"

particle_gym/ChainReach-v0:
  <<: *chain-defaults

particle_gym/ChainBounce-v0:
  <<: *chain-defaults
