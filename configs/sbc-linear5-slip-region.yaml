# The slip grid of configs/sbc-linear5-slip.yaml with the variants that calibrate inside the first
# posterior's region (docs/calibration.md, "The slip grid's failure, probed"): the default fails the
# direction chi-square there (p = 0.0089 at 200 simulations); which of these pass, and why.
# Run: kdbirl sbc configs/sbc-linear5-slip-region.yaml --sims 200 --out runs/sbc-linear5-slip-region
name: sbc-linear5-slip-region
seeds: [0]
env: {size: 5, slip: 0.1, gamma: 0.9, horizon: 10}
reward: {family: linear, true: [1.0, 1.0], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 50, agent: optimal, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl@grid: {inference: grid}
  kdbirl@c500: {inference: grid, calibration_sims: 500}
  # the region's recalibration alone (one more training reward, the first round's h')
  kdbirl@jl99: {inference: grid, rounds: 2, second_round_rewards: 1, second_round_bandwidth: keep, second_round_calibration: region, truncation_mass: 0.99}
  kdbirl@cl99: {inference: grid, likelihood: conditional, rounds: 2, second_round_rewards: 1, second_round_bandwidth: keep, second_round_calibration: region, truncation_mass: 0.99}
  # a full second round
  kdbirl@jr2r99: {inference: grid, rounds: 2, second_round_calibration: region, truncation_mass: 0.99}
  kdbirl@cr2r99: {inference: grid, likelihood: conditional, rounds: 2, second_round_calibration: region, truncation_mass: 0.99}
show_progress: false
