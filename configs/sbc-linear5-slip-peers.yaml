# SBC of every method at its tuned default (issue 24, item 5; docs/calibration.md, "SBC with every
# method at the tuned defaults") on a 5x5 grid with slip 0.1 (dense dynamics), horizon 10, n = 50 optimal-expert pairs: the problem and the seed of
# configs/sbc-linear5-slip.yaml, so the simulations draw the same truths and data; KD-BIRL's keys as there.
# The Gridworld linear family's tuned settings (docs/tuning.md): BIRL as in the SBC configs, AVRIL
# 2000 updates, MaxEnt 200 iterations (a point estimate: kdbirl sbc leaves it out, its SBC is blank),
# NPE 1000 simulations with 100 hidden features, NLE 100 hidden features. npe and nle need kdbirl[sbi].
# Run: kdbirl sbc configs/sbc-linear5-slip-peers.yaml --sims 200 --out runs/sbc-linear5-slip-peers --executor process --workers 2
name: sbc-linear5-slip-peers
seeds: [0]
env: {size: 5, slip: 0.1, gamma: 0.9, horizon: 10}
reward: {family: linear, true: [1.0, 1.0], prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 50, agent: optimal, training_pairs: 1000, training_rewards: 100}
methods:
  kdbirl@grid: {inference: grid}
  kdbirl@paper: {inference: grid, calibration: none, likelihood: joint, repeats: count}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  avril: {steps: 2000}   # docs/tuning.md (Gridworld linear)
  maxent: {max_iter: 200}   # docs/tuning.md (Gridworld linear); a point estimate, no SBC
  npe: {simulations: 1000, hidden_features: 100}   # docs/tuning.md (Gridworld linear)
  nle: {hidden_features: 100}   # docs/tuning.md (Gridworld linear)
show_progress: true
