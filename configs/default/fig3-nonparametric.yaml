# kdbirl: the library's default KD-BIRL (calibrated, tempered SMC); kdbirl@paper: the paper's plain CKDE, NUTS-sampled, as published.
# Paper Figure 3: nonparametric reward (one value per state), 1 at the target, 0 elsewhere, 4x4 grid.
# KD-BIRL uses its nonparametric defaults: K = 1000 training rewards, m = 10000 pairs, h' = 0.4
# (kdbirl/pipeline.py explains why the paper's K = 100, h' = 0.03 is too thin in 16 dimensions).
name: fig3-nonparametric
seeds: [0, 1, 2]
env: {size: 4, slip: 0.0, gamma: 0.9, horizon: 8}
reward: {family: nonparametric, target: [3, 3]}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 10000, training_rewards: 1000}
methods:
  kdbirl: {}
  kdbirl@paper: {inference: nuts, calibration: none, repeats: count}
  avril: {}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  maxent: {}
# decisions from every posterior: the BROIL frontier (CVaR at 95 %), the mean policy's 95 % loss bound
decisions: {alpha: 0.95, lam: [0.0, 0.5, 1.0], delta: 0.05, baseline: none}
