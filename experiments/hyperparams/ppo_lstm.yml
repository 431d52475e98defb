# RecurrentPPO (sb3-contrib) on the error observation with ONE frame: the LSTM is the memory
# that the 4-frame stack of PKMTrackError-v1 stands in for (the standard answer to partial
# observability).  RL Zoo format; train it unmodified with
#   OMP_NUM_THREADS=1 python -m rl_zoo3.train --algo ppo_lstm --env PKMTrackRandomError-v1 \
#       --gym-packages pkm_env --conf-file experiments/hyperparams/ppo_lstm.yml \
#       --env-kwargs frame_stack:1
# (experiments.train: --frame-stack 1).  Values: ppo.yml's (n_envs 8, n_steps 512, gamma 0.9,
# lr 3e-4, log_std_init -2), with a CPU-sized recurrent core: one 64-unit LSTM shared by actor
# and critic (sb3-contrib's default 256-unit LSTMs, one each, ran ~10x slower here: ~45 against
# ~450 steps/s) and a 64-unit head each.  gSDE as in ppo.yml (sde_sample_freq 4): an action's
# log-probability under gSDE does not depend on the sampled noise matrix, so the recurrent
# buffer replays it exactly.  Without gSDE (the first campaign: Gaussian noise, log_std_init -2)
# five seeds at 5e5 steps ended at scaled RMSE 0.30 on the paper track and failed 95 % of the
# random references; PPO itself without gSDE is as slow (seed 0, 2e5 steps: 0.35 against 0.090
# with gSDE; with log_std_init -3 / -4: 1.03 / 1.14), and 4 frames instead of one did not help
# the LSTM (seed 1, 5e5 steps: 0.31).  With gSDE (be2c052, seeds 0-4, 5e5 steps, 22-40 min
# each beside other runs) the final training evaluations are 0.101 / 0.126 / 0.112 / 0.105 /
# 0.096; on the board one heldout episode of 100 terminates (results/agents/README.md).
default: &default
  n_timesteps: !!float 5e5
  policy: 'MlpLstmPolicy'
  normalize: "dict(norm_obs=True, norm_reward=False)"
  n_envs: 8
  n_steps: 512
  batch_size: 512
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 3e-4
  clip_range: 0.2
  use_sde: True
  sde_sample_freq: 4
  policy_kwargs: "dict(log_std_init=-2, lstm_hidden_size=64, shared_lstm=True, enable_critic_lstm=False, net_arch=dict(pi=[64], vf=[64]))"
PKMTrackError-v1: *default
PKMTrackRandomError-v1: *default
