# SAC on the learners' observation (PKMTrackError-v0 / PKMTrackRandomError-v0), RL Zoo format:
#   OMP_NUM_THREADS=1 python -m rl_zoo3.train --algo sac --env PKMTrackRandomError-v0 \
#       --gym-packages pkm_env --conf-file experiments/hyperparams/sac.yml
# Start: RL Zoo's tuned ReacherBulletEnv-v0 (its pybullet defaults: lr 7.3e-4, batch 256,
# ent_coef auto, tau 0.02, train_freq 8 / gradient_steps 8, learning_starts 1e4, gSDE with
# log_std_init -3).  Changed:
# - gamma 0.95 (Zoo: 0.98), as for PPO: short-horizon tracking.
# - buffer_size 3e5 = the whole campaign budget (Zoo: 3e5 too).
# - normalize observations only (VecNormalize outside; the frame stack is inside the env, so
#   the replay buffer stores the stacked, un-normalised observation: RL Zoo's own order).
# - net_arch 64x64 (Zoo: 400x300): measured here (benchmarks/bench_sb3.py, one thread) SAC
#   learns at 156 steps/s with 64x64 and 68 steps/s with 256x256; 3e5 steps x 3 seeds must
#   fit a session.  PPO reached 0.4 mm with 64x64 (ppo.yml).
# - no frame_stack key (see ppo.yml).
# Evidence (issue 10): 1.86 mm after 3e4 steps with this observation.  Not searched yet.
default: &default
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=False)"
  learning_rate: !!float 7.3e-4
  buffer_size: 300000
  batch_size: 256
  ent_coef: 'auto'
  learning_starts: 10000
  gamma: 0.95
  tau: 0.02
  train_freq: 8
  gradient_steps: 8
  use_sde: True
  policy_kwargs: "dict(log_std_init=-3, net_arch=[64, 64])"
PKMTrackError-v0: *default
PKMTrackRandomError-v0: *default
