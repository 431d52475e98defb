# TD3 on the learners' observation (PKMTrackError-v1 / PKMTrackRandomError-v1), RL Zoo format:
#   OMP_NUM_THREADS=1 python -m rl_zoo3.train --algo td3 --env PKMTrackRandomError-v1 \
#       --gym-packages pkm_env --conf-file experiments/hyperparams/td3.yml
# Start: RL Zoo's tuned ReacherBulletEnv-v0 (its pybullet defaults: lr 7e-4, batch 256,
# buffer 2e5, learning_starts 1e4, normal action noise, train_freq 1 / gradient_steps 1).
# Changed:
# - gamma 0.9 (Zoo: 0.98): taken over from the SAC search (experiments/hyperparams/search,
#   results/agents/README.md), where 0.9 beat 0.95 and 0.98 at every learning rate tried;
#   not searched for TD3 itself.
# - noise_std 0.05 (Zoo: 0.1): 10 % of the torque limit is several times the useful torque
#   and throws the platform out of the workspace; the old raw-observation runs used 0.02.
# - buffer_size 3e5 = the campaign budget; net_arch 64x64 (Zoo: 400x300), as for SAC: TD3
#   learns at 229 steps/s here with 64x64, 115 steps/s with 256x256.
# - normalize observations only; no frame_stack key (see ppo.yml).
# - n_timesteps 2e5 (0.2: 3e5): the 0.2 runs' curves were flat from 2e5 steps (final eval
#   on the paper reference, mean of mm, mm, mrad: 0.66 at 2e5, 0.70 and 0.71 at 2.5e5 and
#   3e5, seed 0).  A 2e5-step seed of the retrain took 25 min here (beside a second
#   training) and reached scaled 0.122 on the paper reference (SAC 0.094-0.107): TD3 is
#   not on the 0.3 board, which keeps entries with five seeds or more.
default: &default
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=False)"
  noise_type: 'normal'
  noise_std: 0.05
  learning_rate: !!float 7e-4
  buffer_size: 300000
  batch_size: 256
  learning_starts: 10000
  gamma: 0.9
  train_freq: 1
  gradient_steps: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
PKMTrackError-v1: *default
PKMTrackRandomError-v1: *default
