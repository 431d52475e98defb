# PPO on the learners' observation (PKMTrackError-v1 / PKMTrackRandomError-v1: tracking error
# in error_scale units, 4 frames stacked inside the env), RL Zoo format: train it unmodified with
#   OMP_NUM_THREADS=1 python -m rl_zoo3.train --algo ppo --env PKMTrackRandomError-v1 \
#       --gym-packages pkm_env --conf-file experiments/hyperparams/ppo.yml
# Start: RL Zoo's tuned ReacherBulletEnv-v0 (a two-link arm reaching a target, the Zoo's
# closest task: n_envs 8, n_steps 512, normalize, gSDE with sde_sample_freq 4, log_std_init
# below 0) and Pendulum-v1 (n_epochs 10, gae_lambda 0.95, clip 0.2).  Changed:
# - gamma 0.9 (Zoo: 0.99 / 0.9): the preview covers 10 steps and an error persists a few
#   tens of steps, so a ~10-step horizon sees the consequence of a torque.
# - learning_rate 3e-4 (Zoo Pendulum: 1e-3).
# - normalize observations only: rewards are already in [0, 1].
# - log_std_init -2: useful torques are a few per cent of the limit.
# - net_arch 64x64 (Zoo Reacher: 256x256) keeps the CPU update fast.
# - no frame_stack key: RL Zoo would apply it as VecFrameStack outside VecNormalize; the
#   *Error-v1 ids stack inside the env (`--env-kwargs frame_stack:8` to change it).
# Searched (experiments/hyperparams/search/ppo_lr_gamma.yml, 2e5 steps, seed 0, final
# scaled true RMSE on the paper reference, rerun in 0.3; table in results/agents/README.md):
# lr 3e-4 / 1e-3 gave 0.0901 / 0.1215 at gamma 0.9 and 0.0927 / 0.1221 at gamma 0.95; the
# first PPO campaign (lr 1e-3, gamma 0.95) plateaued from ~3e5 steps to 2e6.
# Also tried (seed 0, 2e6 steps; 10 leaderboard episodes per track, scaled RMSE paper /
# heldout / mismatch; the committed seed 0: 0.0795 / 0.0837 / 0.0741): a tenth of the reward's
# effort weight (experiments.train --action-cost 0.01) 0.0833 / 0.0865 / 0.0799, and 16 frames
# (--frame-stack 16) 0.0978 / 0.1133 / 0.0919.  Neither kept.
default: &default
  n_timesteps: !!float 2e6
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=False)"
  n_envs: 8
  n_steps: 512
  batch_size: 128
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 3e-4
  clip_range: 0.2
  use_sde: True
  sde_sample_freq: 4
  policy_kwargs: "dict(log_std_init=-2, net_arch=dict(pi=[64, 64], vf=[64, 64]))"
PKMTrackError-v1: *default
PKMTrackRandomError-v1: *default
# The estimator-fed observation (PKMTrackFiltered-v1 / PKMTrackRandomFiltered-v1: the MPC's set
# filter as an observer, controllers/observer.py; no frame stack, the filter is the memory):
# the same values, 1.2e6 steps (below).  With the paper filter (filter="set", 6e5 steps,
# 6 seeds) it reaches scaled RMSE ~0.025 on the paper track but 0.18 on the heavier machine
# (the observer trusts the nominal model); with the sound filter (--env-kwargs
# filter:"'sound'", the entry on the board) 0.025 / 0.027 / 0.063 on paper / heldout /
# mismatch at 6e5 steps (one seed, 5 episodes each), still improving (0.026 at 3.5e5, 0.023
# at 5.9e5 in training evaluations).
# Also tried with the sound filter (seed 0, 1.2e6 steps, 10 leaderboard episodes per track;
# the committed seed 0: 0.0211 / 0.0217 / 0.0650): --action-cost 0.01 0.0241 / 0.0279 /
# 0.0630, 256x256 networks (RL Zoo's Reacher size) 0.0263 / 0.0297 / 0.0716, RL Zoo's
# linearly decaying learning rate (search/ppo_filtered_lr_schedule.yml) lin_3e-4 0.0234 /
# 0.0265 / 0.0598 and lin_1e-3 0.0229 / 0.0249 / 0.0682.  A tighter reward scale
# (--error-scale, the env's error_scale, also the features' unit), to keep the reward's slope
# where this learner's errors are (0.1 mm is 0.02 units of 5 mm, where 1 / (1 + c) is flat):
# 2.5x 0.0219 / 0.0240 / 0.0653, 5x (1 mm, 1 mm, 2 mrad) 0.0211 / 0.0220 / 0.0593.  Five
# seeds of 5x (37c80f8, commits e6b6727-dee3e13, 1e6 steps, 7 min each; the full board,
# 20 episodes per seed): 0.0222 [0.0203, 0.0243] / 0.0254 [0.0229, 0.0280] / 0.0620
# [0.0605, 0.0634] against this file's 0.0222 / 0.0245 / 0.0656 — no gain on the nominal
# tracks, so not kept.  Its 2.4e6-step runs (2d67735, seeds 0-3; mean curve over +-5e4
# steps 0.0218 / 0.0233 / 0.0267 at 1e6 / 1.2e6 / 2.4e6) rise after 1.6e6: 1.2e6 is enough.
estimator: &estimator
  <<: *default
  n_timesteps: !!float 1.2e6
PKMTrackFiltered-v1: *estimator
PKMTrackRandomFiltered-v1: *estimator
