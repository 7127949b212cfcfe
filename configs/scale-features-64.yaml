# KD-BIRL's fixed costs at one size (issue 12's l = 64 target): configs/scale-features.yaml's settings
# for KD-BIRL (tempered and plain) and BIRL at l = 64 only, seeds 0-2 (no AVRIL: its nEVD stays
# near 1 here). `kdbirl@paper` reuses `kdbirl`'s training set within a run (kdbirl.reuse); the
# crossover table charges it back, so each variant's total is what it costs alone. Measured: docs/scale.md.
name: scale-features-64
seeds: [0, 1, 2]
env: {size: 64, slip: 0.0, gamma: 0.9}
reward:
  family: features
  features: {kind: rbf, count: 4, width: 0.25}
  true: [1.0, -1.0, 0.5, -0.5]
demos: {expert_pairs: 30, agent: optimal}
sweep: {key: env.size, values: [64]}
metrics: {posterior_evd_samples: 100}   # each posterior-EVD sample is one MDP solve
methods:
  kdbirl: {inference: smc, smc_kernel: rwm, num_samples: 1000}
  kdbirl@paper: {inference: smc, smc_kernel: rwm, num_samples: 1000, calibration: none}
  birl: {alpha: 10.0, step_size: 0.1, num_samples: 1500, warmup_steps: 500, mode: auto}
show_progress: false
