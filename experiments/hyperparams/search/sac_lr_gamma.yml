# SAC search, part 1: learning rate x discount on the 64x64 network of sac.yml,
# at a reduced budget (3e4 steps, seed 0), ranked by the final deterministic evaluation on the
# paper reference (evaluation seeds 900000+, disjoint from the leaderboard's).  Command and
# results: results/agents/README.md.
learning_rate: [3.0e-4, 7.3e-4, 1.5e-3]
gamma: [0.9, 0.95, 0.98]
