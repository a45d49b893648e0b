# SAC hyperparameters, keyed by env id (rl-baselines3-zoo style).
# Script keys: n_timesteps, n_envs, normalize (true or VecNormalize kwargs), policy; every other
# key goes to stable_baselines3.SAC. With n_envs > 1, train_freq counts vectorised steps: each
# train_freq call collects n_envs transitions, then runs gradient_steps updates.

particle_gym/ChainReach-v0: &chain-defaults
  n_timesteps: !!float 5e4
  n_envs: 4
  policy: MlpPolicy
  normalize:
    norm_obs: true
    norm_reward: false
  learning_rate: !!float 1e-3
  buffer_size: 300000
  learning_starts: 5000
  batch_size: 256
  tau: 0.02
  gamma: 0.98
  train_freq: 1
  gradient_steps: 2
  ent_coef: auto
  policy_kwargs:
    net_arch: [256, 256]

particle_gym/ChainBounce-v0:
  <<: *chain-defaults
