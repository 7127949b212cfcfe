# Development set for every method on MountainCar (issue 24, item 3; docs/tuning.md, section
# "MountainCar: every method"): the problem of configs/mountaincar.yaml (gymnasium's physics, 41 x 41
# interpolation MDP, gamma 0.99, 4 RBF bumps of width 0.3 and a bias, 10 expert trajectories of
# gymnasium's 200 steps) with held-out truths drawn from the prior box [-1, 1]^5 in place of its fixed
# gymnasium reward (0, 0, 0, 0, -1). Held-out truths: seeds 1400-1402, disjoint from every other
# config's (tests/test_tuning_configs.py).
# Rule, stated before the table was run (the one of docs/tuning.md): per method, among the candidates
# run on every truth whose mean CPU seconds per fit are within the budget of 120 s, the lowest mean
# nEVD of the posterior mean (on the discretisation, as the harness reports it); candidates within
# one standard error of it tie, and the cheapest of those is chosen (costs within 25 % are one cost:
# then the smaller alpha, then the current setting). Keys NAME@TAG of one method compete; the
# untagged key is the method's current setting in configs/mountaincar.yaml (before this table).
# Chosen (docs/tuning.md has the table): KD-BIRL reward_bandwidth 0.3; BIRL 1000 steps (800 + 200) at
# alpha 1, step 0.1; AVRIL unchanged; MaxEnt max_iter 200. NPE and NLE refuse the task (docs/sbi.md).
#   PYTHONPATH=$PWD nice -n 10 python scripts/tune.py --config configs/mountaincar-dev-all.yaml \
#       --budget-s 120 --out runs/tune/mountaincar.json
name: mountaincar-dev-all
seeds: [1400, 1401, 1402]
env:
  name: mountaincar
  gamma: 0.99
  bins: [41, 41]
  rbf_count: 4
  rbf_width: 0.3
  bias: true
reward:
  family: features
  true: sample
demos:
  expert_trajectories: 10
  training_rewards: 100
  training_pairs: 10000
methods:
  # KD-BIRL: state bandwidth h, reward bandwidth h' (default 0.03), NUTS budget
  kdbirl:          {inference: nuts, calibration: none, state_bandwidth: 0.002, num_samples: 200, warmup_steps: 100}
  kdbirl@h0.0005:  {inference: nuts, calibration: none, state_bandwidth: 0.0005, num_samples: 200, warmup_steps: 100}
  kdbirl@h0.01:    {inference: nuts, calibration: none, state_bandwidth: 0.01, num_samples: 200, warmup_steps: 100}
  kdbirl@r0.1:     {inference: nuts, calibration: none, state_bandwidth: 0.002, reward_bandwidth: 0.1, num_samples: 200, warmup_steps: 100}
  kdbirl@r0.3:     {inference: nuts, calibration: none, state_bandwidth: 0.002, reward_bandwidth: 0.3, num_samples: 200, warmup_steps: 100}
  kdbirl@n100:     {inference: nuts, calibration: none, state_bandwidth: 0.002, num_samples: 100, warmup_steps: 50}
  # added after the first table was seen: h = 0.01 was the grid's edge, and it combined with h' = 0.1
  kdbirl@h0.03:    {inference: nuts, calibration: none, state_bandwidth: 0.03, num_samples: 200, warmup_steps: 100}
  kdbirl@h0.01-r0.1: {inference: nuts, calibration: none, state_bandwidth: 0.01, reward_bandwidth: 0.1, num_samples: 200, warmup_steps: 100}
  # BIRL: Boltzmann confidence x lattice step, 120 PolicyWalk steps each (the config's chain)
  birl:            {num_samples: 80, warmup_steps: 40, step_size: 0.1}
  birl@a10-s0.1:   {num_samples: 80, warmup_steps: 40, step_size: 0.1, alpha: 10.0}
  birl@a100-s0.1:  {num_samples: 80, warmup_steps: 40, step_size: 0.1, alpha: 100.0}
  birl@a10-s0.05:  {num_samples: 80, warmup_steps: 40, step_size: 0.05, alpha: 10.0}
  # added after the first table was seen (BIRL's 120 steps cost 1 CPU s, far under the budget): 1000 steps
  birl@a1-c1000:   {num_samples: 800, warmup_steps: 200, step_size: 0.1}
  birl@a10-c1000:  {num_samples: 800, warmup_steps: 200, step_size: 0.1, alpha: 10.0}
  # AVRIL: regulariser lam (default 1) x updates
  avril:           {steps: 2000}
  avril@l0.1:      {steps: 2000, lam: 0.1}
  avril@l10:       {steps: 2000, lam: 10.0}
  avril@u5000:     {steps: 5000}
  # MaxEnt: Adam's learning rate (default 0.05) x iterations (default 500)
  maxent:          {}
  maxent@lr0.2:    {lr: 0.2}
  maxent@it200:    {max_iter: 200}
metrics:
  posterior_evd_samples: 20
show_progress: false
