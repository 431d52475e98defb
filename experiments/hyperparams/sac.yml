# SAC on the learners' observation (PKMTrackError-v1 / PKMTrackRandomError-v1), RL Zoo format:
#   OMP_NUM_THREADS=1 python -m rl_zoo3.train --algo sac --env PKMTrackRandomError-v1 \
#       --gym-packages pkm_env --conf-file experiments/hyperparams/sac.yml
# Start: RL Zoo's tuned ReacherBulletEnv-v0 (its pybullet defaults: lr 7.3e-4, batch 256,
# ent_coef auto, tau 0.02, train_freq 8 / gradient_steps 8, learning_starts 1e4, gSDE with
# log_std_init -3).  Changed:
# - gamma 0.9 (Zoo: 0.98) and learning_rate 3e-4 (Zoo: 7.3e-4): the search below.
# - buffer_size 3e5 = the whole campaign budget (Zoo: 3e5 too).
# - normalize observations only (VecNormalize outside; the frame stack is inside the env, so
#   the replay buffer stores the stacked, un-normalised observation: RL Zoo's own order).
# - net_arch 64x64 (Zoo: 400x300): measured here (benchmarks/bench_sb3.py, one thread) SAC
#   learns at 156 steps/s with 64x64 and 68 steps/s with 256x256; 3e5 steps x 3 seeds must
#   fit a session.  PPO learns with 64x64 too (ppo.yml).
# - no frame_stack key (see ppo.yml).
# Searched (experiments/hyperparams/search/sac_*.yml, 3e4 steps, final scaled true RMSE on the
# paper reference, rerun in 0.3; table in results/agents/README.md), seed 0: lr 3e-4 / 7.3e-4 /
# 1.5e-3 at gamma 0.9: 0.231 / 0.241 / 0.190; gamma 0.95: 0.282 / 0.456 / 0.277; gamma 0.98:
# 0.533 / 0.562 / 0.676; 256x256 at gamma 0.9, lr 3e-4: 1.341 (and 2x slower).  Seed 1, lr 3e-4:
# gamma 0.8 / 0.9: 0.966 / 0.209.  gamma 0.9 is best at every lr.  lr 1.5e-3 beats 3e-4 on
# seed 0 by 18 % (0.190 / 0.231), more than the two seeds of lr 3e-4 differ (10 %: 0.231 /
# 0.209), so it may be better; lr 3e-4 (0.2's choice) is kept because the committed 5-seed
# campaign used it, until a search over several seeds at the full budget decides.
default: &default
  n_timesteps: !!float 3e5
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
  use_sde: True
  policy_kwargs: "dict(log_std_init=-3, net_arch=[64, 64])"
PKMTrackError-v1: *default
PKMTrackRandomError-v1: *default
