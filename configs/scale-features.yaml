# The crossover study (issue "KD-BIRL at scale"): a feature reward with D = 4 Gaussian bumps on a
# 2 x 2 lattice over the grid (width 0.25 of the side), l = 8 .. 64, 3 seeds, every method
# (l = 128: configs/scale-features-128.yaml, the same settings on one seed).
# KD-BIRL sizes its training set by the rule in kdbirl.pipeline.training_set_size (demos.training_*
# left at auto: K = 158, m = 2 S / f with f = 0.064) and samples by tempered SMC with random-walk moves
# (the batched likelihood makes a population cheap; NUTS's trees saturate on the scale-free cosine
# posterior). Two KD-BIRL variants: `kdbirl`, the default (likelihood tempered, tau calibrated by 200
# simulated experts, each an MDP solve), and `kdbirl@paper`, the paper's plain CKDE posterior
# (calibration: none; same training set, so the same posterior mean up to the power). BIRL picks
# tracked or cold planning per size (mode auto) with alpha = 100, step 0.1: the Gridworld-features
# setting chosen on held-out truths at l = 16 and 32 (configs/gridworld-features-dev-all.yaml,
# docs/tuning.md; step 0.2, chosen at l = 40, left chains stuck on some truths here; the optimal
# experts' choices are nearly deterministic at this reward scale, so alpha = 1 leaves the
# likelihood flat); AVRIL
# gets 2000 updates (its nEVD stays above 0.5 here either way); MaxEnt and NPE at their Gridworld-features
# settings (docs/tuning.md; NLE was not tuned on this family and is left out). Measured time: docs/scale.md,
# and the re-run with every peer in docs/tuning.md ("The crossover with tuned peers").
name: scale-features
seeds: [0, 1, 2]
env: {size: 8, slip: 0.0, gamma: 0.9}
reward:
  family: features
  features: {kind: rbf, count: 4, width: 0.25}
  true: [1.0, -1.0, 0.5, -0.5]
demos: {expert_pairs: 30, agent: optimal}
sweep: {key: env.size, values: [8, 16, 32, 64]}
metrics: {posterior_evd_samples: 100, posterior_evd_rel_se: 0.05}   # each sample one MDP solve; stop at 5 % s.e.
methods:
  kdbirl: {inference: smc, smc_kernel: rwm, num_samples: 1000}
  kdbirl@paper: {inference: smc, smc_kernel: rwm, num_samples: 1000, calibration: none, likelihood: joint, repeats: count}
  birl: {alpha: 100.0, step_size: 0.1, num_samples: 1500, warmup_steps: 500, mode: auto}   # docs/tuning.md
  avril: {steps: 2000}
  maxent: {max_iter: 200}   # docs/tuning.md (Gridworld features)
  npe: {simulations: 1000, hidden_features: 100}   # docs/tuning.md (Gridworld features)
show_progress: false
