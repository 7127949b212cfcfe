# Grid-size sweep (l = 4, 8, 16): wall time and EVD of KD-BIRL, BIRL and AVRIL.
# BIRL's cost grows with the MDP; KD-BIRL's posterior evaluation solves none.
# `kdbirl` is KD-BIRL's default inference (tempered SMC), `kdbirl@nuts` the paper's sampler one
# setting away; docs/bench_inference.md has the measured totals per size.
name: sweep-size
seeds: [0, 1, 2]
env: {size: 4, slip: 0.0, gamma: 0.9}
reward: {family: linear, true: [1.0, 1.0]}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 1000, training_rewards: 100}
sweep: {key: env.size, values: [4, 8, 16]}
methods:
  kdbirl: {}
  kdbirl@nuts: {inference: nuts}
  avril: {steps: 2000}   # docs/tuning.md (Gridworld linear)
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
