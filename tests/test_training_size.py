"""The sizing rule's targets ``M`` (pairs per state) and ``N`` (rewards per kernel) as settings."""
from __future__ import annotations

import math

import pytest

from kdbirl.envs import gridworld_model
from kdbirl.pipeline import KDBIRL, KDBIRLSettings, training_set_size
from kdbirl.rewards import FeatureSpec, LinearReward, make_reward_family


def _rbf16():
    model = gridworld_model(16)
    return model, make_reward_family("features", model, features=FeatureSpec("rbf", 4, 0.25))


def test_defaults_are_the_rule_of_before_and_the_targets_scale_k_and_m():
    model, family = _rbf16()
    kw = dict(reward_bandwidth=0.03, state_bandwidth=0.03, metric="cosine")
    base = training_set_size(family, model, **kw)
    assert base == training_set_size(family, model, matches_per_state=2.0, neighbour_rewards=10.0, **kw)
    f = base.kernel_share
    assert (base.training_rewards, base.training_pairs) == (math.ceil(10 / f), math.ceil(2 * 256 / f))
    more = training_set_size(family, model, matches_per_state=6.0, neighbour_rewards=30.0, **kw)
    assert more.kernel_share == f
    assert (more.training_rewards, more.training_pairs) == (math.ceil(30 / f), math.ceil(6 * 256 / f))
    # the family's floors still hold: the paper's 4 x 4 keeps K = 100, m = 1000 at a small M
    small = gridworld_model(4)
    paper = training_set_size(LinearReward(small), small, matches_per_state=0.5, **kw)
    assert (paper.training_rewards, paper.training_pairs) == (100, 1000)


@pytest.mark.parametrize("key, value", [("matches_per_state", 0.0), ("matches_per_state", math.inf),
                                        ("neighbour_rewards", -1.0), ("neighbour_rewards", True)])
def test_bad_targets_are_refused_naming_the_setting(key, value):
    model, family = _rbf16()
    name = {"matches_per_state": "training_matches", "neighbour_rewards": "training_neighbours"}[key]
    with pytest.raises(ValueError, match=f"{name}: got"):
        training_set_size(family, model, reward_bandwidth=0.03, state_bandwidth=0.03, metric="cosine",
                          **{key: value})


@pytest.mark.parametrize("field", ["training_matches", "training_neighbours"])
def test_settings_validate_the_targets(field):
    with pytest.raises(ValueError, match=field):
        KDBIRLSettings(**{field: 0})


def test_kdbirl_sizes_its_training_set_by_its_settings_unless_k_and_m_are_given():
    model, family = _rbf16()
    kd = KDBIRL(model, family, training_matches=6, training_neighbours=30, calibration="none")
    rule = training_set_size(family, model, reward_bandwidth=0.03, state_bandwidth=0.03, metric="cosine",
                             matches_per_state=6, neighbour_rewards=30)
    assert (kd.training_rewards, kd.training_pairs) == (rule.training_rewards, rule.training_pairs)
    base = KDBIRL(model, family, calibration="none")
    assert abs(kd.training_pairs - 3 * base.training_pairs) <= 3  # three times the pairs, up to rounding
    assert abs(kd.training_rewards - 3 * base.training_rewards) <= 3
    fixed = KDBIRL(model, family, training_rewards=15, training_pairs=150, training_matches=6, calibration="none")
    assert (fixed.training_rewards, fixed.training_pairs) == (15, 150)
