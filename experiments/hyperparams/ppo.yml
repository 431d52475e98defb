# PPO on PKMTrack-v0, RL Zoo format (`python -m rl_zoo3.train --conf-file` accepts this file).
# Start: the Zoo's Pendulum-v1 settings (n_envs 4, n_steps 1024, gae_lambda 0.95, n_epochs 10,
# lr 1e-3, clip 0.2, gSDE).  Tuned here:
# - gamma 0.95 (Zoo: 0.9): the preview covers 10 steps and errors persist a few tens of
#   steps, so a horizon of ~20 steps sees the consequence of a torque; 0.9 learned slower.
# - normalize observations (not rewards, which are already in [0, 1]): poses are in
#   centimetres and actions of a few per cent matter.
# - log_std_init -2: the useful torques are a few per cent of the limit; the default unit
#   exploration noise throws the platform out of the workspace within a few steps.
# - net_arch 64x64 keeps the checkpoint small and the CPU update fast.
# - frame_stack 8: one observation holds no velocity (only measured poses); eight frames
#   (80 ms) let the network difference the noisy poses.  (After 6e4 steps PPO reached a
#   return of 65 without and 69 with it; the MPC gets about 697.)
default: &default
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  frame_stack: 8
  normalize: "dict(norm_obs=True, norm_reward=False)"
  n_envs: 4
  n_steps: 1024
  batch_size: 128
  gae_lambda: 0.95
  gamma: 0.95
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 1e-3
  clip_range: 0.2
  use_sde: True
  sde_sample_freq: 4
  policy_kwargs: "dict(log_std_init=-2, net_arch=dict(pi=[64, 64], vf=[64, 64]))"
PKMTrack-v0: *default
PKMTrackRandom-v0: *default
