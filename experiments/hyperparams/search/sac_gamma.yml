# SAC search, part 3: a shorter horizon than part 1's best (gamma 0.8 against 0.9) at
# learning rate 3e-4, on a second training seed (seed 1) to see the seed-to-seed spread.
gamma: [0.8, 0.9]
learning_rate: [3.0e-4]
