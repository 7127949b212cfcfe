# The crossover study at l = 128 (S = 16384): configs/scale-features.yaml's settings on one seed,
# l = 64 beside it so the crossover section has two sizes. One seed because BIRL's chain costs about
# four times l = 64's per step here; measured time: docs/scale.md.
name: scale-features-128
seeds: [0]
env: {size: 8, slip: 0.0, gamma: 0.9}
reward:
  family: features
  features: {kind: rbf, count: 4, width: 0.25}
  true: [1.0, -1.0, 0.5, -0.5]
demos: {expert_pairs: 30, agent: optimal}
sweep: {key: env.size, values: [64, 128]}
metrics: {posterior_evd_samples: 100, posterior_evd_rel_se: 0.05}   # each sample one MDP solve; stop at 5 % s.e.
methods:
  kdbirl: {inference: smc, smc_kernel: rwm, num_samples: 1000}
  kdbirl@paper: {inference: smc, smc_kernel: rwm, num_samples: 1000, calibration: none, likelihood: joint, repeats: count}
  birl: {alpha: 100.0, step_size: 0.1, num_samples: 1500, warmup_steps: 500, mode: auto}   # docs/tuning.md
  avril: {steps: 2000}
show_progress: false
