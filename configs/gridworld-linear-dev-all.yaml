# Development set for every method on Gridworld linear rewards, the Figure 1 / SBC family (issue 24,
# item 3; docs/tuning.md): l = 4 and 6 (the sweep), gamma 0.9, the 2-D linear reward (the goal
# corner's coordinates), n = 30 optimal pairs, truths drawn from the prior box [-1, 1]^2 as SBC draws
# them, KD-BIRL's training set as in the Figure 1 and SBC configs (K = 100 rewards, m = 1000 pairs).
# Held-out truths: seeds 1200-1202, disjoint from every other config's (tests/test_tuning_configs.py).
# Rule, stated before the table was run: per size and method, among the candidates whose mean wall
# time per run is within the budget of 60 s, the lowest mean nEVD of the posterior mean; candidates
# within one standard error of it tie, and the cheapest of those is chosen. Keys NAME@TAG of one
# method compete; the untagged key is the method's current setting in the family's configs.
# Chosen (both sizes pooled; docs/tuning.md has the table): AVRIL steps 2000; MaxEnt max_iter 200; NPE
# simulations 1000, hidden_features 100; NLE hidden_features 100; BIRL and KD-BIRL unchanged.
#   PYTHONPATH=$PWD python scripts/tune.py --config configs/gridworld-linear-dev-all.yaml \
#       --budget-s 60 --out runs/tune/gridworld-linear.json
name: gridworld-linear-dev-all
seeds: [1200, 1201, 1202]
env: {size: 4, slip: 0.0, gamma: 0.9}
reward: {family: linear, true: sample, prior: {low: -1.0, high: 1.0}}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 1000, training_rewards: 100}
sweep: {key: env.size, values: [4, 6]}
metrics: {posterior_evd_samples: 100}
methods:
  # BIRL: Boltzmann confidence x lattice step, 20 000 Metropolis steps each (the SBC configs')
  birl:            {alpha: 1.0,   step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  birl@a10-s0.05:  {alpha: 10.0,  step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  birl@a10-s0.2:   {alpha: 10.0,  step_size: 0.2,  num_samples: 18000, warmup_steps: 2000}
  birl@a100-s0.05: {alpha: 100.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  birl@a100-s0.2:  {alpha: 100.0, step_size: 0.2,  num_samples: 18000, warmup_steps: 2000}
  # KD-BIRL: bandwidths (state h, reward h'), exact grid posterior (the SBC configs' route)
  kdbirl:          {inference: grid}
  kdbirl@h0.01:    {inference: grid, state_bandwidth: 0.01}
  kdbirl@h0.1:     {inference: grid, state_bandwidth: 0.1}
  kdbirl@r0.01:    {inference: grid, reward_bandwidth: 0.01}
  kdbirl@r0.1:     {inference: grid, reward_bandwidth: 0.1}
  # AVRIL: regulariser lam x updates
  avril:           {}
  avril@l0.1:      {lam: 0.1}
  avril@l10:       {lam: 10.0}
  avril@u2000:     {steps: 2000}
  # MaxEnt: Adam's learning rate x iterations
  maxent:          {}
  maxent@lr0.01:   {lr: 0.01}
  maxent@lr0.2:    {lr: 0.2}
  maxent@it200:    {max_iter: 200}
  # NPE: simulation budget x network (default budget: K = 100 agents)
  npe:             {}
  npe@s1000:       {simulations: 1000}
  npe@s1000-w100:  {simulations: 1000, hidden_features: 100}
  # NLE: network
  nle:             {}
  nle@w100:        {hidden_features: 100}
show_progress: false
