# Development set for configs/sepsis-synthetic.yaml, round 2: the sizing rule's targets
# M = training_matches (pairs per state from neighbouring rewards) and N = training_neighbours
# (rewards per reward kernel) with the bandwidths round 1 kept (h = h' = 0.03), on held-out
# truths (seeds 100-109). Rule stated before the run: the lowest mean nEVD whose whole run
# stays under the time target, a tie within 0.01 going to the cheaper (docs/envs.md).
# M = 2, N = 10 (the defaults) is round 1's `defaults` variant.
# kdbirl run configs/sepsis-dev-sizing.yaml --executor process --workers 2 (about 14 min).
name: sepsis-dev-sizing
seeds: [100, 101, 102, 103, 104, 105, 106, 107, 108, 109]
env:
  name: sepsis
  gamma: 0.9
  horizon: 20
  inadmissible: restrict
  features: [sofa, pc1, pc2, pc3]
reward:
  family: features
  true: sample
demos:
  expert_pairs: 100
  agent: optimal
  training_pairs: auto
  training_rewards: auto
methods:
  kdbirl@M6N10: {inference: smc, state_bandwidth: 0.03, calibration: none, training_matches: 6, training_neighbours: 10}
  kdbirl@M6N30: {inference: smc, state_bandwidth: 0.03, calibration: none, training_matches: 6, training_neighbours: 30}
  kdbirl@M12N10: {inference: smc, state_bandwidth: 0.03, calibration: none, training_matches: 12, training_neighbours: 10}
  kdbirl@M12N30: {inference: smc, state_bandwidth: 0.03, calibration: none, training_matches: 12, training_neighbours: 30}
  kdbirl@M2N30: {inference: smc, state_bandwidth: 0.03, calibration: none, training_matches: 2, training_neighbours: 30}
metrics: {posterior_evd_samples: 100}
show_progress: false
