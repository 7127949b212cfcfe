# ICU-Sepsis with a synthetic truth on the real (MIMIC-III-estimated) dynamics:
# R(s) = w . phi(s) over [sofa, pc1, pc2, pc3] (standardised; zero at the terminal
# states), w drawn from the prior box [-1, 1]^4 with each run's seed.
# Inadmissible actions: restricted (planning and agents never take them).
# Settings, each by a stated rule (none tuned on these seeds' nEVD):
# - KD-BIRL: chosen on HELD-OUT truths, seeds 100-109 (their `true: sample` draws), by
#   the dev set's mean nEVD (docs/envs.md has the table). Round 1, bandwidth rules at the
#   sizing rule's K, m: the published code's sepsis h = 0.4, h' = 0.5 gave 0.487, h = 0.4
#   with the family's h' = 0.03 0.268, Silverman h (0.12) with h' = 0.03 0.176, Silverman
#   both 0.174, the family's defaults h = h' = 0.03 (the paper's) 0.174 (BIRL: 0.162):
#   the defaults kept (a tie, the simplest). Round 2, the sizing rule's targets
#   M (`training_matches`, pairs per state from neighbouring rewards; default 2) and
#   N (`training_neighbours`, rewards per reward kernel; default 10) over the grid
#   M in {2, 6, 12} x N in {10, 30}; rule stated before the round: the lowest dev mean
#   whose whole run stays under the time target, a tie within 0.01 going to the cheaper.
#   M 2 / N 10: 0.174, M 6 / N 10: 0.061, M 2 / N 30: 0.142, M 6 / N 30: 0.039,
#   M 12 / N 10: 0.041, M 12 / N 30: 0.049, so M = 12, N = 10 (K = 158, m = 135116).
#   The paper's untempered likelihood (calibration: none, as the main-job configs);
#   inference by tempered SMC (1000 particles), which samples the same posterior as NUTS
#   in a fraction of the time;
# - BIRL: lattice step 0.1 = 1/20 of the box side, 300 steps of which 100 warm-up;
# - BIRL's alpha, AVRIL's lam, MaxEnt's alpha and NPE's budget: chosen on held-out truths
#   (seeds 1300-1302, sepsis-dev-baselines.yaml and sepsis-dev-peers.yaml; docs/tuning.md);
# - posterior EVD over at most 100 systematic posterior draws, stopping once its Monte Carlo
#   standard error is 5 % of its value (as configs/scale-features*.yaml; results.json records
#   evd_posterior_se and the draws used); each draw is one MDP solve, by the low-rank route near
#   the posterior mean's policy (docs/evaluation.md).
# Needs the extras: pip install -e '.[sepsis,sbi]' (sbi for npe).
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
  kdbirl: {inference: smc, state_bandwidth: 0.03, reward_bandwidth: 0.03, calibration: none, training_matches: 12}
  birl: {num_samples: 200, warmup_steps: 100, step_size: 0.1, alpha: 10.0}   # docs/tuning.md (ICU-Sepsis)
  avril: {encoding: coords, steps: 2000, lam: 0.1}   # docs/tuning.md (ICU-Sepsis)
  maxent: {alpha: 10.0}   # docs/tuning.md (ICU-Sepsis; sepsis-dev-peers.yaml)
  npe: {}                 # docs/tuning.md (ICU-Sepsis): the default budget, worse than uniform at every budget tried
  # nle: over the 60 CPU s budget on ICU-Sepsis at both sizings tried (docs/tuning.md), so not run here
metrics: {posterior_evd_samples: 100, posterior_evd_rel_se: 0.05}
show_progress: false
