# Residual SAC: SAC learns a bounded correction on top of MPCPolicy's torque (positional,
# point estimate).  For experiments.train only: RL Zoo knows neither the residual wrapper nor
# residual_scale.  On a *Error-v1 id the agent sees the tracking-error features of the raw
# observation followed by the MPC's action, frame_stack frames (inside the env), while the
# MPC consumes the raw observation.  Settings of sac.yml, except: the residual is at most
# residual_scale = 5 % of the torque limit; log_std_init -3 starts it near zero so early
# episodes are MPC episodes; learning_starts 2000 (the MPC makes every early episode a good
# one: nothing to gain from a long random phase, whose residual is small anyway); the
# campaign budget is 1e5 steps (the MPC costs ~1 ms per step).
default: &default
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=False)"
  learning_rate: !!float 3e-4
  buffer_size: 100000
  batch_size: 256
  ent_coef: 'auto'
  learning_starts: 2000
  gamma: 0.95
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  use_sde: True
  policy_kwargs: "dict(log_std_init=-3, net_arch=[64, 64])"
  residual_scale: 0.05
PKMTrackError-v1: *default
PKMTrackRandomError-v1: *default
