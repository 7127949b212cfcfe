# SBC of every method at its tuned default (issue 24, item 5; docs/calibration.md, "SBC with every
# method at the tuned defaults") on a 6x6 deterministic grid, horizon 12, n = 40 optimal-expert pairs: the problem and the seed of
# configs/sbc-linear6.yaml, so the simulations draw the same truths and data; KD-BIRL's keys as there.
# The Gridworld linear family's tuned settings (docs/tuning.md): BIRL as in the SBC configs, AVRIL
# 2000 updates, MaxEnt 200 iterations (a point estimate: kdbirl sbc leaves it out, its SBC is blank),
# NPE 1000 simulations with 100 hidden features, NLE 100 hidden features. npe and nle need kdbirl[sbi].
# Run: kdbirl sbc configs/sbc-linear6-peers.yaml --sims 200 --out runs/sbc-linear6-peers --executor process --workers 2
name: sbc-linear6-peers
seeds: [0]
env: {size: 6, slip: 0.0, gamma: 0.9, horizon: 12}
reward: {family: linear, true: [1.0, 0.5], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 40, agent: optimal, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl@grid: {inference: grid}
  kdbirl@paper: {inference: grid, calibration: none, likelihood: joint, repeats: count}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  avril: {steps: 2000}   # docs/tuning.md (Gridworld linear)
  maxent: {max_iter: 200}   # docs/tuning.md (Gridworld linear); a point estimate, no SBC
  npe: {simulations: 1000, hidden_features: 100}   # docs/tuning.md (Gridworld linear)
  nle: {hidden_features: 100}   # docs/tuning.md (Gridworld linear)
show_progress: true
