# PPO hyperparameters, keyed by env id (rl-baselines3-zoo style).
# Script keys: n_timesteps, n_envs, normalize (true or VecNormalize kwargs), policy; every other
# key goes to stable_baselines3.PPO. learning_rate "lin_<x>" decays linearly from x to 0.

particle_gym/ChainReach-v0: &chain-defaults
  n_timesteps: !!float 5e5
  n_envs: 16
  policy: MlpPolicy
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
  policy_kwargs:
    net_arch: [128, 128]
    activation_fn: tanh
    log_std_init: -0.5

particle_gym/ChainBounce-v0:
  <<: *chain-defaults
