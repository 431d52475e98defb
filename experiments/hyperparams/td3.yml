# TD3 on PKMTrack-v0, RL Zoo format.  Start: the Zoo's Pendulum-v1 settings (normal action
# noise 0.1, lr 1e-3, buffer 2e5, gamma 0.98).  Tuned here:
# - gamma 0.95 and learning_starts 2000 (Zoo: 10000), as for SAC.
# - noise_std 0.02: exploration noise of 10 % of the torque limit already drives the platform
#   out of the workspace; the useful torques are a few per cent.
# - normalize observations only; net_arch 64x64.
# - frame_stack 8, as in ppo.yml.
# For experiments.train (stack, then normalise).  RL Zoo normalises before it stacks, which
# breaks its off-policy replay buffer with frame_stack + normalize: use ppo.yml with RL Zoo.
default: &default
  n_timesteps: !!float 6e4
  policy: 'MlpPolicy'
  frame_stack: 8
  normalize: "dict(norm_obs=True, norm_reward=False)"
  noise_type: 'normal'
  noise_std: 0.02
  learning_rate: !!float 1e-3
  buffer_size: 200000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.95
  train_freq: 1
  gradient_steps: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
PKMTrack-v0: *default
PKMTrackRandom-v0: *default
