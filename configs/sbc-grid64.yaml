# SBC at l = 64 (issue 25): 64x64 deterministic grid, linear reward, n = 30 optimal pairs, training set
# by the sizing rule (K = 100 agents with enough pairs each, so the default calibration's leave-one-out
# route serves: every training agent is a simulated expert scored without its own pairs).
# `kdbirl@grid` is the default KD-BIRL (calibration_truths: training), `kdbirl@prior` the old protocol.
# Run: kdbirl sbc configs/sbc-grid64.yaml --sims 100 --out runs/sbc-grid64  (about 10 s a simulation)
name: sbc-grid64
seeds: [0]
env: {size: 64, slip: 0.0, gamma: 0.9}
reward: {family: linear, true: [0.5, 1.0], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 30, agent: optimal}
methods:
  kdbirl@grid: {inference: grid}
  kdbirl@prior: {inference: grid, calibration_truths: prior}
show_progress: true
