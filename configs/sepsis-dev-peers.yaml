# Development set for NPE, NLE and MaxEnt on ICU-Sepsis synthetic (issue 24, item 3; docs/tuning.md,
# "ICU-Sepsis synthetic"): the problem of configs/sepsis-synthetic.yaml (feature reward over
# [sofa, pc1, pc2, pc3], truths drawn from the prior, n = 100 optimal pairs, gamma 0.9, horizon 20,
# inadmissible actions restricted) on the held-out truths of sepsis-dev-baselines.yaml, seeds
# 1300-1302 (disjoint from every reported config's; tests/test_tuning_configs.py).
# Budget rule, stated before this grid ran: the family's, 60 CPU s per run, counting the whole fit
# (NPE's and NLE's simulations and training included: tune.py fits every cell afresh, as one data
# set would be fitted; in `kdbirl run` the training is shared by a config's seeds and the report
# says so); a fit is stopped at 65 CPU s, recorded as over the budget and not run on the other truths
# (NPE's and NLE's cost does not depend on the truth: the same simulations and training for each). NPE's candidates: the default budget (as many simulations as KD-BIRL's default
# sizing has agents), 200 and 1000 simulations, and the Gridworld families' choice (1000, 100 hidden
# units); NLE's: its default (KD-BIRL's default sizing) and the sizing sepsis-synthetic.yaml's
# KD-BIRL uses (K = 158, m = 135116); MaxEnt's: its defaults, fewer steps, a larger step size, and
# (added after the first truth's MaxEnt rows, 0.46-0.47, by BIRL's finding on this family) alpha 10.
# Choice among those within the budget by the rule of configs/gridworld-features-dev-all.yaml.
# Chosen: MaxEnt alpha 10 (0.019); NPE its default budget (every candidate worse than uniform,
# 1.05-1.30); NLE none (both sizings over the budget). Applied to sepsis-synthetic.yaml.
#   PYTHONPATH=$PWD nice -n 10 python scripts/tune.py --config configs/sepsis-dev-peers.yaml \
#       --budget-s 60 --stop-at-cpu-s 65 --out runs/tune/sepsis-peers.json
name: sepsis-dev-peers
seeds: [1300, 1301, 1302]
env:
  name: sepsis
  gamma: 0.9
  horizon: 20
  inadmissible: restrict
  features: [sofa, pc1, pc2, pc3]
reward:
  family: features
  true: sample
demos:
  expert_pairs: 100
  agent: optimal
  training_pairs: auto
  training_rewards: auto
methods:
  maxent:          {}
  maxent@it200:    {max_iter: 200}
  maxent@lr0.2:    {lr: 0.2}
  maxent@a10:      {alpha: 10.0}      # added after truth 1300's MaxEnt rows (docs/tuning.md)
  npe:             {}
  npe@s200:        {simulations: 200}
  npe@s1000:       {simulations: 1000}
  npe@s1000-w100:  {simulations: 1000, hidden_features: 100}
  nle:             {}
  nle@k158:        {training_rewards: 158, training_pairs: 135116}
metrics: {posterior_evd_samples: 100}
show_progress: false
