# Development set for configs/sepsis-synthetic.yaml, round 1: KD-BIRL's bandwidth rules at the
# sizing rule's default K, m, on held-out truths (seeds 100-109, never the reported seeds 0-2),
# BIRL beside them as a reference. Pick: the lowest mean nEVD (docs/envs.md has the table).
# kdbirl run configs/sepsis-dev-bandwidths.yaml --executor process --workers 2 (about 9 min).
name: sepsis-dev-bandwidths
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
  kdbirl@published: {inference: smc, state_bandwidth: 0.4, reward_bandwidth: 0.5, calibration: none}
  kdbirl@family-reward: {inference: smc, state_bandwidth: 0.4, calibration: none}
  kdbirl@silverman-state: {inference: smc, state_bandwidth: silverman, calibration: none}
  kdbirl@defaults: {inference: smc, state_bandwidth: 0.03, calibration: none}
  kdbirl@silverman: {inference: smc, state_bandwidth: silverman, reward_bandwidth: silverman, calibration: none}
  birl: {num_samples: 200, warmup_steps: 100, step_size: 0.1}
metrics: {posterior_evd_samples: 100}
show_progress: false
