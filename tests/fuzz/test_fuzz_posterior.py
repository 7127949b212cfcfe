"""Posterior under random samples, weights, bases and chain counts (NaN and inf included):
it is built or names the field, and what is built has finite summaries and saves whole."""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from kdbirl.posterior import Posterior

ELEMENTS = st.floats(-1e6, 1e6, allow_nan=False) | st.sampled_from([0.0, math.nan, math.inf, -math.inf])
N = st.integers(0, 6)


def arrays(shape):
    return hnp.arrays(np.float64, shape, elements=ELEMENTS)


def weights(n):
    uniform = st.just(np.full(n, 1.0 / max(n, 1)))
    raw = hnp.arrays(np.float64, st.sampled_from([(n,), (n + 1,), ()]),
                     elements=st.floats(0, 10) | st.sampled_from([-1.0, math.nan, math.inf]))
    normalised = raw.map(lambda w: w / w.sum() if w.ndim and np.isfinite(w).all() and w.sum() > 0 else w)
    return st.none() | uniform | normalised


@st.composite
def posterior_args(draw):
    n, s, d = draw(N), draw(st.integers(0, 4)), draw(st.integers(1, 3))
    lazy = draw(st.booleans())
    kwargs = {"num_chains": draw(st.sampled_from([1, 2, 3, 0, -1, True, 1.5]))}
    if lazy:
        kwargs["param_samples"] = draw(arrays(st.sampled_from([(n, d), (n,), (n, d + 1)])))
        kwargs["reward_basis"] = draw(arrays(st.sampled_from([(s, d), (s, d + 1), (s,)])))
    else:
        kwargs["reward_samples"] = draw(arrays(st.sampled_from([(n, s), (n,), (n, s, 1)])))
        if draw(st.booleans()):
            kwargs["param_samples"] = draw(arrays(st.sampled_from([(n, d), (n + 1, d)])))
    kwargs["weights"] = draw(weights(n))
    kwargs["as_list"] = draw(st.booleans())
    return kwargs


@given(posterior_args(), st.sampled_from(["m", "", None]))
def test_posteriors_are_built_or_name_the_field(boundary, kwargs, method):
    as_list = kwargs.pop("as_list")
    if as_list:
        kwargs = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in kwargs.items()}
    post = boundary(Posterior, method, **kwargs)
    if isinstance(post, ValueError):
        return
    for summary in (post.mean_reward, post.std_reward, *post.credible_interval(0.9)):
        assert summary.shape == (post.num_states,) and torch.isfinite(summary).all(), summary
    if post.param_samples is not None:
        assert torch.isfinite(post.mean_params).all()
    assert post.chains().shape[0] == post.num_chains
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "p.safetensors"
        post.save(path)
        assert [p.name for p in Path(folder).iterdir()] == ["p.safetensors"]  # no temporary left
        back = Posterior.load(path)
        assert torch.equal(back.mean_reward, post.mean_reward)


def _built(kwargs):
    """The posterior of ``posterior_args``' fields, or ``None`` where they are invalid (the first test's case)."""
    kwargs.pop("as_list")
    try:
        return Posterior("m", **kwargs)
    except ValueError:
        return None


@given(posterior_args(), st.sampled_from([True, False, "yes", 1, None]))
def test_intervals_up_to_scale_are_unit_bounded_or_name_the_field(kwargs, up_to_scale):
    post = _built(kwargs)
    if post is None:
        return
    if not isinstance(up_to_scale, bool):
        with pytest.raises(ValueError, match="up_to_scale: got"):
            post.credible_interval(0.9, up_to_scale=up_to_scale)
        return
    nonzero = bool((post.reward_norms()[post.sample_weights > 0] > 0).any())
    if up_to_scale and not nonzero:
        with pytest.raises(ValueError, match="up_to_scale: every sample's reward is zero"):
            post.credible_interval(0.9, up_to_scale=True)
        return
    lo, hi = post.credible_interval(0.9, up_to_scale=up_to_scale)
    assert lo.shape == hi.shape == (post.num_states,) and bool((lo <= hi).all())
    if up_to_scale:
        assert bool((lo >= -1 - 1e-12).all() and (hi <= 1 + 1e-12).all())


@given(posterior_args(), arrays(st.sampled_from([(0,), (1,), (2,), (4,), (3, 1)])))
def test_coverage_up_to_scale_is_a_share_or_none_or_names_the_field(kwargs, truth):
    from kdbirl.metrics import posterior_coverage

    post = _built(kwargs)
    if post is None:
        return
    good_truth = truth.shape == (post.num_states,) and bool(np.isfinite(truth).all())
    has_direction = bool((post.reward_norms()[post.sample_weights > 0] > 0).any())
    if not good_truth:
        with pytest.raises(ValueError, match="true_reward|lower, upper"):
            posterior_coverage(post, torch.as_tensor(truth), up_to_scale=True)
        return
    if not np.any(truth):
        assert posterior_coverage(post, torch.as_tensor(truth), up_to_scale=True) is None
        return
    if not has_direction:
        with pytest.raises(ValueError, match="up_to_scale: every sample's reward is zero"):
            posterior_coverage(post, torch.as_tensor(truth), up_to_scale=True)
        return
    share = posterior_coverage(post, torch.as_tensor(truth), up_to_scale=True)
    assert 0.0 <= share <= 1.0
    # the same truth at another positive scale covers the same states
    assert posterior_coverage(post, torch.as_tensor(truth) * 7.0, up_to_scale=True) == share
