# Development set for every method on Gridworld feature rewards, the crossover family (issue 24,
# item 3; docs/tuning.md): l = 16 and 32 (the sweep), gamma 0.9, a feature reward of 4 RBF bumps
# (width 0.25), n = 30 optimal pairs, truths drawn from the prior box [-1, 1]^4: the problem of
# configs/scale-features.yaml with held-out truths in place of its fixed [1, -1, 0.5, -0.5].
# Held-out truths: seeds 1100-1102, disjoint from every other config's (tests/test_tuning_configs.py).
# Rule, stated before the table was run: per size and method, among the candidates whose mean wall
# time per run is within the budget of 60 s, the lowest mean nEVD of the posterior mean; candidates
# within one standard error of it tie, and the cheapest of those is chosen. Keys NAME@TAG of one
# method compete; the untagged key is the method's current setting in the family's configs.
# Chosen (every size pooled; docs/tuning.md has the table): BIRL alpha 100, step 0.1; KD-BIRL, AVRIL
# and NLE unchanged; MaxEnt max_iter 200; NPE simulations 1000, hidden_features 100. The untagged keys
# are the settings before this table (BIRL's was alpha 100, step 0.2). Candidates not run on every
# truth (the session's CPU ran out) are listed in docs/tuning.md.
#   PYTHONPATH=$PWD python scripts/tune.py --config configs/gridworld-features-dev-all.yaml \
#       --budget-s 60 --out runs/tune/gridworld-features.json
name: gridworld-features-dev-all
seeds: [1100, 1101, 1102]
env: {size: 16, slip: 0.0, gamma: 0.9}
reward:
  family: features
  features: {kind: rbf, count: 4, width: 0.25}
  true: sample
demos: {expert_pairs: 30, agent: optimal}
sweep: {key: env.size, values: [16, 32]}
metrics: {posterior_evd_samples: 100}
methods:
  # BIRL: Boltzmann confidence x lattice step, 2000 Metropolis steps each
  birl:            {alpha: 100.0, step_size: 0.2, num_samples: 1500, warmup_steps: 500, mode: auto}
  birl@a100-s0.1:  {alpha: 100.0, step_size: 0.1, num_samples: 1500, warmup_steps: 500, mode: auto}
  birl@a30-s0.1:   {alpha: 30.0,  step_size: 0.1, num_samples: 1500, warmup_steps: 500, mode: auto}
  birl@a30-s0.2:   {alpha: 30.0,  step_size: 0.2, num_samples: 1500, warmup_steps: 500, mode: auto}
  birl@a10-s0.1:   {alpha: 10.0,  step_size: 0.1, num_samples: 1500, warmup_steps: 500, mode: auto}
  birl@a10-s0.2:   {alpha: 10.0,  step_size: 0.2, num_samples: 1500, warmup_steps: 500, mode: auto}
  # KD-BIRL: bandwidths (state h, reward h') at the default sizing, then the sizing at the defaults
  kdbirl:          {inference: smc, smc_kernel: rwm, num_samples: 1000}
  kdbirl@h0.01:    {inference: smc, smc_kernel: rwm, num_samples: 1000, state_bandwidth: 0.01}
  kdbirl@h0.1:     {inference: smc, smc_kernel: rwm, num_samples: 1000, state_bandwidth: 0.1}
  kdbirl@r0.01:    {inference: smc, smc_kernel: rwm, num_samples: 1000, reward_bandwidth: 0.01}
  kdbirl@r0.1:     {inference: smc, smc_kernel: rwm, num_samples: 1000, reward_bandwidth: 0.1}
  kdbirl@m1:       {inference: smc, smc_kernel: rwm, num_samples: 1000, training_matches: 1.0}
  kdbirl@m4:       {inference: smc, smc_kernel: rwm, num_samples: 1000, training_matches: 4.0}
  kdbirl@k5:       {inference: smc, smc_kernel: rwm, num_samples: 1000, training_neighbours: 5.0}
  kdbirl@k20:      {inference: smc, smc_kernel: rwm, num_samples: 1000, training_neighbours: 20.0}
  # AVRIL: regulariser lam x updates
  avril:           {steps: 2000}
  avril@l0.1-u2000: {steps: 2000, lam: 0.1}
  avril@l10-u2000: {steps: 2000, lam: 10.0}
  avril@l1-u5000:  {steps: 5000}
  avril@l0.1-u5000: {steps: 5000, lam: 0.1}
  # MaxEnt: Adam's learning rate x iterations
  maxent:          {}
  maxent@lr0.01:   {lr: 0.01}
  maxent@lr0.2:    {lr: 0.2}
  maxent@it200:    {max_iter: 200}
  maxent@lr0.2-it200: {lr: 0.2, max_iter: 200}
  # NPE: simulation budget x network (default budget: KD-BIRL's K agents)
  npe:             {}
  npe@s1000:       {simulations: 1000}
  npe@s1000-w100:  {simulations: 1000, hidden_features: 100}
  # NLE: network
  nle:             {}
  nle@w100:        {hidden_features: 100}
show_progress: false
