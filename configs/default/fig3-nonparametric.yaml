# Paper Figure 3: nonparametric reward (one value per state), 1 at the target, 0 elsewhere, 4x4 grid.
name: fig3-nonparametric
seeds: [0, 1, 2]
env: {size: 4, slip: 0.0, gamma: 0.9, horizon: 8}
reward: {family: nonparametric, target: [3, 3]}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl: {inference: nuts}
  avril: {}
  birl: {alpha: 1.0, step_size: 0.05, steps: 20000, burn_in: 2000}
