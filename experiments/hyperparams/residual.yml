# Residual SAC: SAC learns a bounded correction on top of MPCPolicy's torque (positional,
# point estimate).  Same settings as sac.yml; the residual is at most residual_scale times the
# torque limit, and log_std_init -3 starts it near zero so early episodes are MPC episodes.
# For experiments.train only (RL Zoo knows neither the residual wrapper nor residual_scale).
default: &default
  n_timesteps: !!float 3e4
  policy: 'MlpPolicy'
  frame_stack: 8
  normalize: "dict(norm_obs=True, norm_reward=False)"
  learning_rate: !!float 3e-4
  buffer_size: 200000
  batch_size: 256
  learning_starts: 1000
  gamma: 0.95
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  use_sde: True
  policy_kwargs: "dict(log_std_init=-3, net_arch=[64, 64])"
  residual_scale: 0.05
PKMTrack-v0: *default
PKMTrackRandom-v0: *default
