# SAC search, part 2: network size at the learning rate and discount of sac.yml (the
# RL Zoo "medium" size, 256x256; 400x300 learns ~3x slower than 64x64 here), same budget and
# ranking as sac_lr_gamma.yml.
policy_kwargs: ["dict(log_std_init=-3, net_arch=[256, 256])"]
