# ICU-Sepsis with a synthetic truth on the real (MIMIC-III-estimated) dynamics:
# R(s) = w . phi(s) over [sofa, pc1, pc2, pc3] (standardised; zero at the terminal
# states), w drawn from the prior box [-1, 1]^4 with each run's seed.
# Inadmissible actions: restricted (planning and agents never take them).
# Needs the extra: pip install -e '.[sepsis]'.
name: sepsis-synthetic
seeds: [0, 1, 2]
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
  training_pairs: 5000
  training_rewards: 50
methods:
  kdbirl: {inference: nuts, reward_metric: euclidean, state_bandwidth: 0.25, reward_bandwidth: 20,
           num_samples: 300, warmup_steps: 200}
  birl: {num_samples: 200, warmup_steps: 100, step_size: 0.1}
  avril: {encoding: coords, steps: 2000}
show_progress: false
