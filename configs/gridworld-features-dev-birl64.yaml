# Development set for BIRL at l = 64 on Gridworld feature rewards (issue 24, item 3; docs/tuning.md):
# the regime of configs/scale-features-64.yaml (gamma 0.9, 4 RBF bumps of width 0.25, n = 30 optimal
# pairs) with held-out truths drawn from the prior box [-1, 1]^4, to see whether the setting chosen at
# l = 16 / 32 carries over to l = 64. Seeds 1100-1102, disjoint from every reported config's.
# Rule as in configs/gridworld-features-dev-all.yaml (budget 60 CPU s per run).
# Result (docs/tuning.md): step 0.1 at alpha 100 (mean nEVD 0.026) and 10 (0.043) tie; step 0.2: 0.119.
#   PYTHONPATH=$PWD python scripts/tune.py --config configs/gridworld-features-dev-birl64.yaml \
#       --budget-s 60 --out runs/tune/gridworld-features-64.json
name: gridworld-features-dev-birl64
seeds: [1100, 1101, 1102]
env: {size: 64, slip: 0.0, gamma: 0.9}
reward:
  family: features
  features: {kind: rbf, count: 4, width: 0.25}
  true: sample
demos: {expert_pairs: 30, agent: optimal}
metrics: {posterior_evd_samples: 100}
methods:
  birl:            {alpha: 100.0, step_size: 0.2, num_samples: 1500, warmup_steps: 500, mode: auto}
  birl@a100-s0.1:  {alpha: 100.0, step_size: 0.1, num_samples: 1500, warmup_steps: 500, mode: auto}
  birl@a10-s0.1:   {alpha: 10.0,  step_size: 0.1, num_samples: 1500, warmup_steps: 500, mode: auto}
show_progress: false
