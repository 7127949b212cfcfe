# Demonstration-count sweep: n expert pairs from 5 to 200 on the Figure 1 setting.
name: sweep-demos
seeds: [0, 1, 2]
env: {size: 4, slip: 0.0, gamma: 0.9, horizon: 8}
reward: {family: linear, true: [-1.0, 1.0]}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 1000, training_rewards: 100}
sweep: {key: demos.expert_pairs, values: [5, 10, 30, 60, 100, 200]}
methods:
  kdbirl: {inference: nuts}
  kdbirl@grid: {inference: grid}
  avril: {}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
