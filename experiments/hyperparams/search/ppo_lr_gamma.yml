# PPO check (the 2e6-step PPO plateaued from ~3e5 steps): learning rate x discount
# at 2e5 steps, seed 0, ranked like the SAC search (final evaluation on the paper reference).
learning_rate: [3.0e-4, 1.0e-3]
gamma: [0.9, 0.95]
