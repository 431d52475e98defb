# PPO on the estimator-fed observation (sound filter): the committed campaign's constant
# learning rate 3e-4 against RL Zoo's linear decay to zero ("lin_<start>"), at 1.2e6 steps,
# seed 0; the learning curve of the constant rate still falls slowly at the end.
learning_rate: ["lin_3e-4", "lin_1e-3"]
