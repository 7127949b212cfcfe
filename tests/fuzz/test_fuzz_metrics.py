"""The truth's returns (kdbirl.metrics.truth_returns): any reward and tie tolerance either gives
two finite returns, the optimal at least the uniform policy's, or one ValueError naming the field."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kdbirl.envs.gridworld import gridworld_model
from kdbirl.metrics import truth_returns

MODEL = gridworld_model(3, slip=0.1)

values = st.one_of(st.floats(-1e3, 1e3), st.just(math.nan), st.just(math.inf), st.just(-math.inf))


@settings(deadline=None)  # examples: the profile (tests/fuzz/conftest.py)
@given(st.lists(values, min_size=0, max_size=12), st.one_of(st.floats(-1.0, 1e-3), st.just(math.nan)))
def test_truth_returns_succeed_or_name_the_field(reward, tie_tol):
    r = torch.tensor(reward, dtype=torch.float64)
    good_reward = r.numel() == 9 and bool(torch.isfinite(r).all())
    good_tol = tie_tol == tie_tol and tie_tol >= 0.0
    if good_reward and good_tol:
        optimal, uniform = truth_returns(MODEL, r, tie_tol=tie_tol)
        assert math.isfinite(optimal) and math.isfinite(uniform)
        assert optimal >= uniform - 1e-8 * max(1.0, abs(uniform))
        return
    with pytest.raises(ValueError, match="true_reward" if not good_reward else "tie_tol"):
        truth_returns(MODEL, r, tie_tol=tie_tol)
