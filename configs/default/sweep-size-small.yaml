# kdbirl: the library's default KD-BIRL (calibrated, tempered SMC); kdbirl@paper: the paper's plain CKDE, NUTS-sampled, as published.
# A small grid-size sweep for the main job: wall time and EVD of every method as l grows.
name: sweep-size-small
seeds: [0, 1]
env: {size: 4, slip: 0.0, gamma: 0.9}
reward: {family: linear, true: [1.0, 1.0]}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 1000, training_rewards: 100}
metrics: {reference: exact}   # the expert model's exact posterior: each method's W1 to it (docs/calibration.md)
sweep: {key: env.size, values: [4, 6, 8]}
methods:
  kdbirl: {}
  kdbirl@paper: {inference: nuts, num_samples: 500, warmup_steps: 300, calibration: none, repeats: count}
  avril: {}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 4000, warmup_steps: 1000}
