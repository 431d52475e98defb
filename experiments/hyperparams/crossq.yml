# CrossQ (sb3-contrib: batch-normalised critics, no target network, a high update-to-data
# ratio without the cost) on the estimator-fed observation.  RL Zoo format:
#   OMP_NUM_THREADS=1 python -m rl_zoo3.train --algo crossq --env PKMTrackRandomFiltered-v1 \
#       --gym-packages pkm_env --conf-file experiments/hyperparams/crossq.yml
# Values: sac.yml's lr and gamma; CPU-sized networks (CrossQ's default critic of 2048 units
# ran at ~4 steps/s here): 64x64 actor, 256x256 batch-normalised critic.
# Budget 6e4 steps (~12 min per seed with sbx, --framework jax, here): the committed
# crossq-filtered-sound runs.  Their curves (mean of 5 seeds, scaled RMSE on the paper
# reference) still fell slowly at the end: 0.065 / 0.046 / 0.043 at 4e4 / 5e4 / 6e4 steps.
default: &default
  n_timesteps: !!float 6e4
  policy: 'MlpPolicy'
  normalize: "dict(norm_obs=True, norm_reward=False)"
  learning_rate: !!float 3e-4
  buffer_size: 300000
  batch_size: 256
  ent_coef: 'auto'
  learning_starts: 10000
  gamma: 0.9
  train_freq: 8
  gradient_steps: 8
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[256, 256]))"
PKMTrackFiltered-v1: *default
PKMTrackRandomFiltered-v1: *default
