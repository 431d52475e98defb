# SAC learning a bounded correction of the REFERENCE MPC (incremental, point estimate), the
# residual=reference counterpart of residual.yml (which corrects the positional Exp. 1 MPC).
# The incremental MPC adds its increment to its own last output (MPCPolicy(increment_from=
# "planned")): with the applied torque as its u_{t-1}, its integral action would treat the
# correction as a disturbance and cancel it.  For experiments.train only (RL Zoo knows
# neither the residual wrapper nor residual_scale).  Settings of residual.yml.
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
