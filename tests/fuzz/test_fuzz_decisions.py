"""Bad settings of kdbirl.decisions fail with one ValueError naming the field (property-based at the edges)."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kdbirl.decisions import cvar, evd_distribution, loss_bound, query_states, robust_policy
from kdbirl.envs.gridworld import gridworld_model
from kdbirl.posterior import Posterior

MODEL = gridworld_model(3)
R = torch.randn(8, 9, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
UNIFORM = torch.full((9, 5), 0.2, dtype=torch.float64)

outside_alpha = st.one_of(st.floats(max_value=0.0), st.floats(min_value=1.0, exclude_min=True),
                          st.just(math.nan), st.just(math.inf))
outside_lam = st.one_of(st.floats(max_value=0.0, exclude_max=True), st.floats(min_value=1.0, exclude_min=True),
                        st.just(math.nan))
outside_delta = st.one_of(st.floats(max_value=0.0), st.floats(min_value=1.0), st.just(math.nan))


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(outside_alpha)
def test_alpha_outside_zero_one(alpha):
    with pytest.raises(ValueError, match="alpha"):
        robust_policy(MODEL, R, alpha=alpha)
    with pytest.raises(ValueError, match="alpha"):
        cvar([1.0, 2.0], alpha=alpha)


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(outside_lam)
def test_lam_outside_zero_one(lam):
    with pytest.raises(ValueError, match="lam"):
        robust_policy(MODEL, R, lam=lam)


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(outside_delta)
def test_delta_outside_zero_one(delta):
    with pytest.raises(ValueError, match="delta"):
        loss_bound(MODEL, UNIFORM, R, delta=delta)


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(st.floats(0.001, 1.0), st.floats(0.0, 1.0))
def test_edges_inside_the_ranges_are_accepted(alpha, lam):
    result = robust_policy(MODEL, R, alpha=alpha, lam=lam)
    assert result.policy.shape == (9, 5)


def test_zero_samples_and_wrong_states():
    with pytest.raises(ValueError, match="reward_samples"):
        robust_policy(MODEL, torch.zeros(0, 9, dtype=torch.float64))
    with pytest.raises(ValueError, match="reward_samples"):
        robust_policy(MODEL, torch.zeros(4, 8, dtype=torch.float64))
    with pytest.raises(ValueError, match="reward_samples"):
        evd_distribution(MODEL, UNIFORM, torch.full((2, 9), math.nan))
    with pytest.raises(ValueError, match="reward_samples"):
        query_states(MODEL, Posterior("x", reward_samples=torch.zeros(3, 4)))
    with pytest.raises(ValueError, match="values"):
        cvar([], alpha=0.5)


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=8, max_size=8)
       .filter(lambda w: any(not math.isfinite(x) or x < 0 for x in w) or sum(w) <= 0))
def test_bad_weights(w):
    with pytest.raises(ValueError, match="weights"):
        robust_policy(MODEL, R, w)
    with pytest.raises(ValueError, match="weights"):
        loss_bound(MODEL, UNIFORM, R, w)


def test_weights_shape_and_posterior_conflict():
    with pytest.raises(ValueError, match="weights"):
        robust_policy(MODEL, R, torch.ones(7))
    with pytest.raises(ValueError, match="weights"):
        robust_policy(MODEL, R, torch.zeros(8))
    with pytest.raises(ValueError, match="weights"):
        robust_policy(MODEL, Posterior("x", reward_samples=R), torch.ones(8))


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(st.floats(-1.0, 2.0).filter(lambda x: abs(x - 0.2) > 1e-6))
def test_baseline_rows_must_sum_to_one(p):
    bad = UNIFORM.clone()
    bad[4, 0] = p
    with pytest.raises(ValueError, match="baseline"):
        robust_policy(MODEL, R, baseline=bad)


def test_baseline_shape_and_sign():
    with pytest.raises(ValueError, match="baseline"):
        robust_policy(MODEL, R, baseline=torch.full((9, 4), 0.25, dtype=torch.float64))
    neg = UNIFORM.clone()
    neg[0] = torch.tensor([1.2, -0.2, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="baseline"):
        robust_policy(MODEL, R, baseline=neg)
    with pytest.raises(ValueError, match="policy"):
        loss_bound(MODEL, UNIFORM[:, :4], R)


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(st.one_of(st.integers(max_value=0), st.integers(min_value=10)))
def test_k_out_of_range(k):
    with pytest.raises(ValueError, match="k"):
        query_states(MODEL, R, k=k)


def test_k_counts_the_excluded_states_and_criterion_is_checked():
    with pytest.raises(ValueError, match="k"):
        query_states(MODEL, R, k=9, exclude=[0])
    with pytest.raises(ValueError, match="exclude"):
        query_states(MODEL, R, exclude=[9])
    with pytest.raises(ValueError, match="criterion"):
        query_states(MODEL, R, criterion="entropy")
    assert query_states(MODEL, R, k=8, exclude=[0]).shape == (8,)
