# Grid-size sweep (l = 4, 8, 16), one seed: KD-BIRL with tempered SMC (random-walk and HMC moves) against BIRL.
# Issue 11's size-sweep target; the measured totals are in docs/bench_inference.md.
name: sweep-size-smc
seeds: [0]
env: {size: 4, slip: 0.0, gamma: 0.9}
reward: {family: linear, true: [1.0, 1.0]}
demos: {expert_pairs: 30, agent: optimal, training_pairs: 1000, training_rewards: 100}
sweep: {key: env.size, values: [4, 8, 16]}
methods:
  kdbirl: {inference: smc}
  kdbirl@smc-hmc: {inference: smc, smc_kernel: hmc, smc_mcmc_steps: 5}
  birl: {alpha: 1.0, step_size: 0.05, num_samples: 18000, warmup_steps: 2000}
