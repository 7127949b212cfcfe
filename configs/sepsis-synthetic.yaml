# ICU-Sepsis with a synthetic truth on the real (MIMIC-III-estimated) dynamics:
# R(s) = w . phi(s) over [sofa, pc1, pc2, pc3] (standardised; zero at the terminal
# states), w drawn from the prior box [-1, 1]^4 with each run's seed.
# Inadmissible actions: restricted (planning and agents never take them).
# Settings, each by a stated rule (none tuned on these seeds' nEVD):
# - KD-BIRL: the family's cosine reward distance (the optimal policy depends only on w's
#   direction), the published KD-BIRL code's sepsis bandwidths h = 0.4, h' = 0.5
#   (METHODS.md section 4), the paper's untempered likelihood (calibration: none, as the
#   main-job configs), and K, m by the project's sizing rule (auto: K = 100, m = 2107 here);
#   inference by tempered SMC (1000 particles), which samples the same posterior as NUTS
#   (300 draws: nEVD 0.057 / 0.235 / 0.223 on seeds 0-2, SMC 0.060 / 0.246 / 0.233) in
#   0.1-0.2 s instead of 6-60 s;
# - BIRL: lattice step 0.1 = 1/20 of the box side, 300 steps of which 100 warm-up;
# - posterior EVD over 100 systematic posterior draws (its Monte Carlo standard error is
#   at most a tenth of the EVD's posterior spread; each draw is one MDP solve).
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
  training_pairs: auto
  training_rewards: auto
methods:
  kdbirl: {inference: smc, state_bandwidth: 0.4, reward_bandwidth: 0.5, calibration: none}
  birl: {num_samples: 200, warmup_steps: 100, step_size: 0.1}
  avril: {encoding: coords, steps: 2000}
metrics: {posterior_evd_samples: 100}
show_progress: false
