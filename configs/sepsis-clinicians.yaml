# ICU-Sepsis with the clinicians as the expert: demonstrations are sampled from the
# package's clinicians' policy (estimated from MIMIC-III), so there is no true reward.
# Reported (kdbirl.behaviour): the posterior over w per feature with 90 % intervals,
# held-out action log-likelihood and agreement of the greedy and Boltzmann policies of
# the posterior mean, and the survival probability of planning on it, against the
# clinicians' policy and a uniform one.
# Inadmissible actions: the package's default semantics ("mean"): the clinicians'
# policy itself puts 15.6 % of its mass on actions the package lists as inadmissible.
# Settings by the rules of configs/sepsis-synthetic.yaml, except that KD-BIRL keeps its
# default tempered likelihood (calibration: tempering): here the credible intervals of w
# are the result, and tempering is what makes their coverage nominal (docs/calibration.md).
# The sizing rule gives K = 100, m = 52652 (Boltzmann training agents: every action counts);
# inference by tempered SMC, as in the synthetic config.
# Needs the extra: pip install -e '.[sepsis]'.
name: sepsis-clinicians
seeds: [0, 1, 2]
env:
  name: sepsis
  gamma: 0.9
  horizon: 20
  inadmissible: mean
  features: [sofa, pc1, pc2, pc3]
reward:
  family: features
demos:
  expert: clinicians
  expert_pairs: 100
  agent: boltzmann
  alpha: 5.0
  training_pairs: auto
  training_rewards: auto
methods:
  kdbirl: {inference: smc, state_bandwidth: 0.4, reward_bandwidth: 0.5}
  birl: {alpha: 5.0, num_samples: 200, warmup_steps: 100, step_size: 0.1}
  avril: {encoding: coords, steps: 2000}
show_progress: false
