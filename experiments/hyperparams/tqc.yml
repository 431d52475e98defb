# TQC (sb3-contrib: truncated quantile critics, SAC's successor on continuous control) on the
# estimator-fed observation (PKMTrackFiltered-v1 / PKMTrackRandomFiltered-v1,
# controllers/observer.py).  RL Zoo format:
#   OMP_NUM_THREADS=1 python -m rl_zoo3.train --algo tqc --env PKMTrackRandomFiltered-v1 \
#       --gym-packages pkm_env --conf-file experiments/hyperparams/tqc.yml
# Values: sac.yml's (the lr x gamma search there: lr 3e-4, gamma 0.9; 64x64 networks; one
# gradient step per environment step, in blocks of 8), with TQC's defaults of 2 critics x 25
# quantiles, the top 2 dropped per net; no gSDE (sbx, the faster backend, has none).
default: &default
  n_timesteps: !!float 1.5e5
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=False)"
  learning_rate: !!float 3e-4
  buffer_size: 300000
  batch_size: 256
  ent_coef: 'auto'
  learning_starts: 10000
  gamma: 0.9
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  top_quantiles_to_drop_per_net: 2
  policy_kwargs: "dict(log_std_init=-3, net_arch=[64, 64], n_critics=2, n_quantiles=25)"
PKMTrackFiltered-v1: *default
PKMTrackRandomFiltered-v1: *default
