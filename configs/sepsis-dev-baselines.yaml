# Development set for the baselines on ICU-Sepsis synthetic (issue 24, item 3; docs/tuning.md): the
# problem of configs/sepsis-synthetic.yaml (feature reward over [sofa, pc1, pc2, pc3], truths drawn
# from the prior, n = 100 optimal pairs, gamma 0.9, horizon 20, inadmissible actions restricted) on
# held-out truths, seeds 1300-1302, disjoint from every other config's (tests/test_tuning_configs.py).
# KD-BIRL's settings were chosen before (sepsis-dev-bandwidths.yaml, sepsis-dev-sizing.yaml).
# Rule as in configs/gridworld-features-dev-all.yaml; budget 60 CPU s per run. Chosen: BIRL alpha 10,
# AVRIL lam 0.1 (either AVRIL setting is worse than uniform on 2 of 3 truths); MaxEnt dropped (over budget). The untagged keys
# are sepsis-synthetic.yaml's settings (MaxEnt's: the method's defaults).
#   PYTHONPATH=$PWD python scripts/tune.py --config configs/sepsis-dev-baselines.yaml \
#       --budget-s 60 --out runs/tune/sepsis.json
name: sepsis-dev-baselines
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
  birl:            {num_samples: 200, warmup_steps: 100, step_size: 0.1}
  birl@a10:        {num_samples: 200, warmup_steps: 100, step_size: 0.1, alpha: 10.0}
  birl@a100:       {num_samples: 200, warmup_steps: 100, step_size: 0.1, alpha: 100.0}
  avril:           {encoding: coords, steps: 2000}
  avril@l0.1:      {encoding: coords, steps: 2000, lam: 0.1}
  maxent:          {}
  maxent@it200:    {max_iter: 200}
metrics: {posterior_evd_samples: 100}
show_progress: false
