# kdbirl: the library's default KD-BIRL (calibrated, tempered SMC); kdbirl@paper: the paper's plain CKDE, NUTS-sampled, as published.
# Paper Figures 1 and 2, top row / panel a: linear reward beta = [-1, 1] on a 4x4 grid.
name: fig1-beta-neg
seeds: [0, 1, 2]
env: {size: 4, slip: 0.0, gamma: 0.9, horizon: 8}
reward: {family: linear, true: [-1.0, 1.0]}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 1000, training_rewards: 100}
metrics: {reference: exact}   # the expert model's exact posterior: each method's W1 to it (docs/calibration.md)
methods:
  kdbirl: {}
  kdbirl@grid: {inference: grid, grid_resolution: 101}
  kdbirl@paper: {inference: nuts, state_bandwidth: 0.03, reward_bandwidth: 0.03, num_samples: 1000, warmup_steps: 500, calibration: none, repeats: count}
  avril: {}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  maxent: {max_iter: 200}   # docs/tuning.md (Gridworld linear)
  npe: {simulations: 1000, hidden_features: 100}   # docs/tuning.md
  nle: {hidden_features: 100}   # docs/tuning.md
# decisions from every posterior: the BROIL frontier (CVaR at 95 %), the mean policy's 95 % loss bound
decisions: {alpha: 0.95, lam: [0.0, 0.5, 1.0], delta: 0.05, baseline: none}
