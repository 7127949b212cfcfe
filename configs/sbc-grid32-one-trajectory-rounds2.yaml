# SBC of the conditional two-round KD-BIRL (issue 27 item 3, region calibration) on issue 27's 32 x 32 problem:
# linear reward, n = 30 optimal pairs from one trajectory of horizon 64, training set by the sizing rule.
# Run: kdbirl sbc configs/sbc-grid32-one-trajectory-rounds2.yaml --sims 100 --out runs/sbc-grid32-one-trajectory-rounds2
# (`--methods KEY` for one; docs/calibration.md, "The two-round conditional on every problem", has all three)
name: sbc-grid32-one-trajectory-rounds2
seeds: [0]
env: {size: 32, slip: 0.0, gamma: 0.9, horizon: 64}
reward: {family: linear, true: [0.5, 1.0], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 30, agent: optimal}
methods:
  kdbirl@cr2r: {inference: grid, likelihood: conditional, rounds: 2, second_round_calibration: region}
  kdbirl@cr2r99: {inference: grid, likelihood: conditional, rounds: 2, second_round_calibration: region, truncation_mass: 0.99}
  kdbirl@grid: {inference: grid}   # the default
show_progress: false
