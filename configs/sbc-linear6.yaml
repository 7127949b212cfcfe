# SBC on a third linear problem: 6x6 deterministic grid, horizon 12, n = 40 optimal-expert pairs.
# `reward.true` is ignored by `kdbirl sbc` (truths come from the prior box).
# Run: kdbirl sbc configs/sbc-linear6.yaml --sims 200 --out runs/sbc-linear6
name: sbc-linear6
seeds: [0]
env: {size: 6, slip: 0.0, gamma: 0.9, horizon: 12}
reward: {family: linear, true: [1.0, 0.5], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 40, agent: optimal, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl@grid: {inference: grid}
  kdbirl@paper: {inference: grid, calibration: none, likelihood: joint, repeats: count}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  avril: {steps: 2000}   # docs/tuning.md (Gridworld linear)
show_progress: true
