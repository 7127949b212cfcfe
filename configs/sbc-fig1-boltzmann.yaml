# SBC on the paper's Figure 1 problem: 4x4 grid, linear reward, Boltzmann experts (alpha = 1), n = 30 pairs.
# `reward.true` is ignored by `kdbirl sbc` (truths are drawn from the prior box); it keeps the
# file an ordinary experiment config. Run: kdbirl sbc configs/sbc-fig1-boltzmann.yaml --sims 200 --out runs/sbc-fig1-boltzmann
name: sbc-fig1-boltzmann
seeds: [0]
env: {size: 4, slip: 0.0, gamma: 0.9, horizon: 8}
reward: {family: linear, true: [-1.0, 1.0], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 30, agent: boltzmann, alpha: 1.0, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl@grid: {inference: grid}
  kdbirl@paper: {inference: grid, calibration: none, likelihood: joint, repeats: count}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  avril: {}
show_progress: true
