# The main job's calibration check (make report): simulation-based calibration of default KD-BIRL
# (calibrated, tempered SMC) beside the paper's plain CKDE (its exact grid posterior, which NUTS
# targets), on the paper's Figure 1 problem: 4x4 grid, linear reward, optimal experts, n = 30.
# Truths are drawn from the prior box; `reward.true` only keeps the file an ordinary config.
# Run: kdbirl sbc configs/sbc-default.yaml --sims 100 --out runs/default/fig1-beta-neg
name: sbc-default
seeds: [0]
env: {size: 4, slip: 0.0, gamma: 0.9, horizon: 8}
reward: {family: linear, true: [-1.0, 1.0], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl: {}
  kdbirl@paper: {inference: grid, calibration: none, repeats: count}
