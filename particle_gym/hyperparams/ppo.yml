# PPO hyperparameters of the particle_gym tasks, in rl-baselines3-zoo's format. Read as they are
# by agents/train.py and by
#   python -m rl_zoo3.train --algo ppo --env particle_gym/ChainReach-v0 \
#       --gym-packages particle_gym -conf particle_gym/hyperparams/ppo.yml
# particle_gym/hyperparams/__init__.py describes the format (and what train.py accepts).
#
# `default` is the entry for an env id that has none of its own (a new task): both the zoo
# ("Using 'default' hyperparameters") and train.py (a line saying so) fall back to it. It holds
# the settings both chain tasks were tuned and measured with (docs/training.md).

default: &chain-defaults
  n_timesteps: !!float 5e5
  n_envs: 16
  policy: MlpPolicy
  # VecNormalize on observations and rewards (its gamma is the one below)
  normalize: true
  n_steps: 256
  batch_size: 512
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
  # actions start with std exp(-0.5) = 0.6 rather than 1, so fewer of them are clipped at +-1
  policy_kwargs: "dict(net_arch=[128, 128], activation_fn=nn.Tanh, log_std_init=-0.5)"

particle_gym/ChainReach-v0:
  <<: *chain-defaults

particle_gym/ChainBounce-v0:
  <<: *chain-defaults
