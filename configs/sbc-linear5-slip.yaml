# SBC on a second linear problem: 5x5 grid with slip 0.1 (dense dynamics), horizon 10, n = 50
# optimal-expert pairs. `reward.true` is ignored by `kdbirl sbc` (truths come from the prior box).
name: sbc-linear5-slip
seeds: [0]
env: {size: 5, slip: 0.1, gamma: 0.9, horizon: 10}
reward: {family: linear, true: [1.0, 1.0], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 50, agent: optimal, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl@grid: {inference: grid}
  kdbirl@paper: {inference: grid, calibration: none, likelihood: joint, repeats: count}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  avril: {steps: 2000}   # docs/tuning.md (Gridworld linear)
show_progress: true
