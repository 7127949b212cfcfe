"""kdbirl: Bayesian inverse reinforcement learning with conditional kernel
density likelihoods (KD-BIRL), with AVRIL and BIRL baselines.

Importing the package registers the Gridworld as ``kdbirl/Gridworld-v0``.
"""
from __future__ import annotations

import gymnasium as gym

from kdbirl.demos import Demonstrations, TrainingSet, Trajectories, encode_pairs, expert_demonstrations, training_set
from kdbirl.envs import GridworldEnv, TabularMDP, gridworld_model
from kdbirl.likelihood import CKDELikelihood
from kdbirl.posterior import Posterior
from kdbirl.rewards import FeatureReward, LinearReward, NonparametricReward, RewardFamily, make_reward_family

__version__ = "0.1.0"

if "kdbirl/Gridworld-v0" not in gym.registry:
    gym.register(id="kdbirl/Gridworld-v0", entry_point="kdbirl.envs.gridworld:GridworldEnv")


__all__ = [
    "CKDELikelihood", "Demonstrations", "FeatureReward", "GridworldEnv", "LinearReward",
    "NonparametricReward", "Posterior", "RewardFamily", "TabularMDP", "TrainingSet", "Trajectories",
    "encode_pairs", "expert_demonstrations", "gridworld_model", "make_reward_family", "training_set",
]
