# MountainCar-v0 with gymnasium's own physics and reward: the expert drives to the flag, paying
# -1 per step until it gets there. Rewards R(x) = w . phi(x) over 4 Gaussian bumps on a 2 x 2
# lattice over the (position, velocity) box (width 0.3 of the unit square) and a constant feature
# ("bias"), all zero once the car has reached the flag; the truth w = (0, 0, 0, 0, -1) is gymnasium's
# reward; the prior box is [-1, 1]^5. Agents plan by value iteration on a 41 x 41 interpolation MDP
# of the known dynamics and act in the continuous task by a one-step lookahead
# (kdbirl/envs/control.py, kdbirl/envs/mountaincar.py).
# AVRIL's protocol: 1, 3, 7, 10, 15 expert trajectories of gymnasium's 200 steps; each method's
# apprentice (planning on its posterior-mean reward) is scored by its discounted return under the
# true reward, beside the expert's and a random agent's (report section "control"). NPE and NLE refuse
# this task in one line (their simulator is the tabular model's agents; docs/sbi.md).
name: mountaincar
seeds: [0, 1]
env:
  name: mountaincar
  gamma: 0.99
  bins: [41, 41]
  rbf_count: 4
  rbf_width: 0.3
  bias: true
reward:
  family: features
  true: [0, 0, 0, 0, -1]
demos:
  expert_trajectories: 10
  training_rewards: 100
  training_pairs: 10000
sweep:
  key: demos.expert_trajectories
  values: [1, 3, 7, 10, 15]
methods:
  # settings chosen on held-out truths (configs/mountaincar-dev-all.yaml, docs/tuning.md, "MountainCar:
  # every method"): KD-BIRL's h' = 0.3 (was the family default 0.03), BIRL's chain of 1000 steps (was
  # 120), AVRIL unchanged, MaxEnt (new here) max_iter 200
  kdbirl: {inference: nuts, calibration: none, state_bandwidth: 0.002, reward_bandwidth: 0.3, num_samples: 200, warmup_steps: 100}
  birl: {num_samples: 800, warmup_steps: 200, step_size: 0.1}
  avril: {steps: 2000}
  maxent: {max_iter: 200}
metrics:
  posterior_evd_samples: 20
show_progress: false
