# SBC on the goal-reward family of paper Figure 3: one free reward per state of the 4x4 grid,
# prior U[0, 1]^16, optimal experts, n = 30. The test quantities include the argmax (goal) state.
# KD-BIRL runs NUTS here (16 parameters; the grid posterior needs d <= 3), so a simulation
# costs seconds: run tens, not hundreds. `reward.target` is ignored by `kdbirl sbc`.
name: sbc-goal
seeds: [0]
env: {size: 4, slip: 0.0, gamma: 0.9, horizon: 8}
reward: {family: nonparametric, target: [3, 3], prior: {low: 0.0, high: 1.0}}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 10000, training_rewards: 1000}
methods:
  kdbirl: {inference: nuts, num_samples: 500, warmup_steps: 300}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  avril: {}
show_progress: true
