# Issue 27's 40 x 40 RBF problem (configs/gridworld-features-40-rbf.yaml: gamma 0.95, n = 50 optimal pairs,
# 4 RBF features, truths drawn from the prior) against its exact posterior: `metrics.reference: exact`
# samples the expert model's posterior (4 parameters, beyond a grid) by 64 random-walk Metropolis chains
# started at the truth, and records each method's `nevd_minus_exact` (docs/calibration.md, "The exact
# posterior beyond 3 parameters"). Seeds 0-3 are the issue's four truths.
#   kdbirl run configs/reference-rbf40.yaml --out runs/reference-rbf40
name: reference-rbf40
seeds: [0, 1, 2, 3, 4, 5, 6, 7]
env: {size: 40, slip: 0.0, gamma: 0.95}
reward:
  family: features
  features: {kind: rbf, count: 4, width: 0.25}
  true: sample
demos: {expert_pairs: 50, agent: optimal}
metrics: {posterior_evd_samples: 100, reference: exact}
methods:
  kdbirl: {inference: smc, smc_kernel: rwm, num_samples: 1000}
  kdbirl@cr2r99: {inference: smc, smc_kernel: rwm, num_samples: 1000, likelihood: conditional, rounds: 2,
                  second_round_calibration: region, truncation_mass: 0.99}
  kdbirl@cr2r: {inference: smc, smc_kernel: rwm, num_samples: 1000, likelihood: conditional, rounds: 2,
                second_round_calibration: region}
show_progress: false
