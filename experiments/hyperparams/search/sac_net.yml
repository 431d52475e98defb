# SAC search, part 2: the RL Zoo "medium" network size (256x256; 400x300 learns ~3x slower
# than 64x64 here) at the best point of part 1 (gamma 0.9, learning rate 3e-4), same budget
# (3e4 steps, seed 0) and ranking as sac_lr_gamma.yml.
gamma: [0.9]
learning_rate: [3.0e-4]
policy_kwargs: ["dict(log_std_init=-3, net_arch=[256, 256])"]
