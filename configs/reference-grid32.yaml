# Issue 27's 32 x 32 problem (linear reward, n = 30 optimal pairs from one trajectory of horizon 64) on
# 20 truths drawn from the prior, every method against the exact posterior of the expert model
# (`metrics.reference: exact`, a 101^2 grid): `nevd_minus_exact` per method and run, BIRL at its defaults
# beside KD-BIRL's default and the two-round conditional (docs/calibration.md, "The exact posterior as
# the yardstick").
#   kdbirl run configs/reference-grid32.yaml --out runs/reference-grid32
name: reference-grid32
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
env: {size: 32, slip: 0.0, gamma: 0.9, horizon: 64}
reward: {family: linear, true: sample, prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 30, agent: optimal}
metrics: {posterior_evd_samples: 100, reference: exact}
methods:
  birl: {}
  kdbirl: {}
  kdbirl@cr2r99: {likelihood: conditional, rounds: 2, second_round_calibration: region, truncation_mass: 0.99}
  kdbirl@cr2r: {likelihood: conditional, rounds: 2, second_round_calibration: region}
show_progress: false
