# MountainCar-v0 (gymnasium's physics) with a synthetic feature reward over (position, velocity):
# R(x) = w . phi(x), phi = 4 Gaussian bumps on a 2 x 2 lattice over the state box (width 0.3 of the
# unit square), zero once the car has reached the flag; w drawn from the prior box [-1, 1]^4 with each
# run's seed. Agents plan by value iteration on a 41 x 41 interpolation MDP of the known dynamics and
# act in the continuous task by a one-step lookahead (kdbirl/envs/control.py).
# AVRIL's protocol: 1, 3, 7, 10, 15 expert trajectories of gymnasium's 200 steps; every method's
# apprentice (planning on its posterior-mean reward) is scored by its return under the true reward.
name: mountaincar
seeds: [0, 1, 2]
env:
  name: mountaincar
  gamma: 0.99
  bins: [41, 41]
  rbf_count: 4
  rbf_width: 0.3
reward:
  family: features
  true: sample
demos:
  expert_trajectories: 10
  training_rewards: 200
  training_pairs: 20000
sweep:
  key: demos.expert_trajectories
  values: [1, 3, 7, 10, 15]
methods:
  kdbirl: {inference: nuts, calibration: none, state_bandwidth: 0.002, num_samples: 300, warmup_steps: 200}
  birl: {num_samples: 200, warmup_steps: 100}
  avril: {steps: 2000}
metrics:
  posterior_evd_samples: 100
show_progress: false
