"""BIRL baseline: PolicyWalk (Ramachandran and Amir, 2007) with policy tracking."""
from __future__ import annotations

from baselines.birl.likelihood import ExpertCounts, boltzmann_log_likelihood
from baselines.birl.method import BIRLMethod, BIRLSettings
from baselines.birl.policywalk import PolicyWalk
from baselines.birl.tracking import (
    FeatureRewardTracker, PolicyTracker, StateRewardTracker, TrackerCache, make_tracker, track_optimal_q,
)

__all__ = [
    "BIRLMethod", "BIRLSettings", "ExpertCounts", "FeatureRewardTracker", "PolicyTracker", "PolicyWalk",
    "StateRewardTracker", "TrackerCache", "boltzmann_log_likelihood", "make_tracker",
    "track_optimal_q",
]
