# The nonparametric end of the crossover study: one free reward per state (1 at cell (3, 3)),
# l = 4, 6, 8, 3 seeds. KD-BIRL keeps its nonparametric training set (K = 1000, m = 10000,
# h' = 0.4: the S-dimensional reward kernel has no neighbours for the sizing rule to count, see
# kdbirl.pipeline.training_set_size); BIRL tracks its policy (cheap for per-state rewards).
name: scale-nonparametric
seeds: [0, 1, 2]
env: {size: 4, slip: 0.0, gamma: 0.9}
reward: {family: nonparametric, target: [3, 3]}
demos: {expert_pairs: 30, agent: optimal}
sweep: {key: env.size, values: [4, 6, 8]}
methods:
  kdbirl: {inference: nuts, num_samples: 500, warmup_steps: 500}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
  avril: {steps: 2000}
show_progress: false
