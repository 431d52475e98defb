# SAC on PKMTrack-v0, RL Zoo format.  Start: the Zoo's Pendulum-v1 settings (lr 1e-3,
# otherwise the SB3 defaults).  Tuned here:
# - gamma 0.95 (SB3: 0.99), as for PPO: short-horizon tracking.
# - learning_starts 2000, buffer 2e5: the 2-core budget allows ~1e5 steps in total.
# - normalize observations only (see ppo.yml); use_sde with log_std_init -3 so that the initial
#   exploration is a few per cent of the torque limit rather than all of it.
# - net_arch 64x64 (SB3: 256x256) keeps updates fast on the CPU and checkpoints < 1 MB.
# - frame_stack 8, as in ppo.yml.
# For experiments.train (stack, then normalise).  RL Zoo normalises before it stacks, which
# breaks its off-policy replay buffer with frame_stack + normalize: use ppo.yml with RL Zoo.
default: &default
  n_timesteps: !!float 6e4
  policy: 'MlpPolicy'
  frame_stack: 8
  normalize: "dict(norm_obs=True, norm_reward=False)"
  learning_rate: !!float 1e-3
  buffer_size: 200000
  batch_size: 256
  learning_starts: 2000
  gamma: 0.95
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  use_sde: True
  policy_kwargs: "dict(log_std_init=-3, net_arch=[64, 64])"
PKMTrack-v0: *default
PKMTrackRandom-v0: *default
