# SBC of KD-BIRL's second round of training rewards (issue 27 item 3) on the paper's Figure 1 problem
# (boltzmann experts), beside the default one-round KD-BIRL in the same run: 4x4 grid, linear reward, n = 30.
# Run: kdbirl sbc configs/sbc-fig1-boltzmann-rounds2.yaml --sims 100 --out runs/sbc-fig1-boltzmann-rounds2
name: sbc-fig1-boltzmann-rounds2
seeds: [0]
env: {size: 4, slip: 0.0, gamma: 0.9, horizon: 8}
reward: {family: linear, true: [-1.0, 1.0], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 30, agent: boltzmann, alpha: 1.0, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl@grid: {inference: grid}
  kdbirl@r2: {inference: grid, rounds: 2}
  kdbirl@cr2: {inference: grid, likelihood: conditional, rounds: 2}
  kdbirl@cr2r: {inference: grid, likelihood: conditional, rounds: 2, second_round_calibration: region}
  kdbirl@cr2r99: {inference: grid, likelihood: conditional, rounds: 2, second_round_calibration: region, truncation_mass: 0.99}
show_progress: false
