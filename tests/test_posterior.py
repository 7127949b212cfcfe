"""Lazy posteriors (parameters and a reward basis) summarise exactly as materialised ones."""
import math

import pytest
import torch

from kdbirl import io, metrics
from kdbirl.envs import gridworld_model
from kdbirl.posterior import Posterior
from kdbirl.rewards import FeatureSpec, make_reward_family

F64 = torch.float64


def _pair(weighted: bool, seed: int = 0):
    model = gridworld_model(6)
    family = make_reward_family("features", model, features=FeatureSpec("rbf", 4, 0.3))
    gen = torch.Generator().manual_seed(seed)
    theta = family.sample_prior(300, gen)
    w = None
    if weighted:  # a grid-like weighting: many exact zeros
        w = torch.rand(300, generator=gen, dtype=F64).pow(4) * (torch.rand(300, generator=gen, dtype=F64) > 0.5)
        w = w / w.sum()
    lazy = Posterior("t", param_samples=theta, weights=w, reward_basis=family.basis)
    full = Posterior("t", reward_samples=family.rewards(theta), param_samples=theta, weights=w)
    return model, family, lazy, full


@pytest.mark.parametrize("weighted", [False, True])
def test_lazy_summaries_equal_materialised(weighted, monkeypatch):
    model, family, lazy, full = _pair(weighted)
    assert lazy.is_lazy and not full.is_lazy
    torch.testing.assert_close(lazy.mean_reward, full.mean_reward, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(lazy.std_reward, full.std_reward, rtol=1e-9, atol=1e-12)
    monkeypatch.setattr("kdbirl.posterior._BLOCK_ELEMENTS", 1000)  # several state blocks
    for level in (0.5, 0.9):
        lo, hi = lazy.credible_interval(level)
        lo_f, hi_f = full.credible_interval(level)
        # the same samples picked; their values agree to the rounding of the two matrix products
        torch.testing.assert_close(lo, lo_f, rtol=1e-13, atol=1e-14)
        torch.testing.assert_close(hi, hi_f, rtol=1e-13, atol=1e-14)
    truth = family.rewards(family.sample_prior(1, torch.Generator().manual_seed(9))[0])
    assert metrics.posterior_coverage(lazy, truth) == metrics.posterior_coverage(full, truth)
    assert metrics.posterior_evd(model, truth, lazy, max_samples=50) == pytest.approx(
        metrics.posterior_evd(model, truth, full.reward_samples, full.weights, max_samples=50), abs=1e-12)
    ref = Posterior("r", reward_samples=full.reward_samples[:40] + 0.1)
    assert metrics.posterior_wasserstein1(lazy, ref) == pytest.approx(
        metrics.wasserstein1(full.reward_samples, ref.reward_samples, full.weights), rel=1e-12)
    torch.testing.assert_close(lazy.reward_samples, full.reward_samples)


def test_quantiles_match_a_hand_computed_weighted_quantile():
    x = torch.tensor([[3.0], [1.0], [2.0], [4.0]], dtype=F64)
    w = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=F64)  # sorted: 1 (0.2), 2 (0.5), 3 (0.6), 4 (1.0)
    post = Posterior("t", reward_samples=x, weights=w)
    lo, hi = post.credible_interval(0.5)  # quantiles 0.25 and 0.75
    assert lo.item() == 2.0 and hi.item() == 4.0


def test_lazy_posterior_round_trips_and_old_files_load(tmp_path):
    _, _, lazy, full = _pair(True)
    lazy.save(tmp_path / "lazy.safetensors")
    back = Posterior.load(tmp_path / "lazy.safetensors")
    assert back.is_lazy and torch.equal(back.param_samples, lazy.param_samples)
    torch.testing.assert_close(back.mean_reward, lazy.mean_reward, rtol=0, atol=0)
    # a format-1 file of the earlier release (reward samples stored)
    io.save_tensors(tmp_path / "v1.safetensors", {"reward_samples": full.reward_samples, "weights": full.weights},
                    kind="posterior", metadata={"method": "old", "num_chains": 1, "diagnostics": {}, "timings": {}},
                    version=1)
    old = Posterior.load(tmp_path / "v1.safetensors")
    assert not old.is_lazy and torch.equal(old.reward_samples, full.reward_samples)


def test_lazy_posterior_rejects_inconsistent_inputs():
    basis = torch.ones(5, 2, dtype=F64)
    with pytest.raises(ValueError, match="reward_basis"):
        Posterior("t", param_samples=torch.ones(3, 4), reward_basis=basis)
    with pytest.raises(ValueError, match="reward_samples"):
        Posterior("t", reward_samples=torch.ones(3, 5), param_samples=torch.ones(3, 2), reward_basis=basis)
    with pytest.raises(ValueError, match="reward_samples"):
        Posterior("t")


@pytest.mark.parametrize("n", [1, 2, 7, 1000])
def test_equal_weight_quantiles_are_the_kth_smallest(n):
    from kdbirl.posterior import _weighted_quantiles

    gen = torch.Generator().manual_seed(n)
    x = torch.randint(0, 5, (n, 33), generator=gen).to(torch.float64)  # many ties
    for q in (0.0, 0.05, 0.5, 0.95, 1.0):
        k = min(n, max(1, math.ceil(q * n - 1e-9)))
        assert torch.equal(_weighted_quantiles(x, None, (q,))[0], torch.kthvalue(x.T, k, dim=-1).values)
    w = torch.rand(n, generator=gen, dtype=torch.float64)
    lo, hi = _weighted_quantiles(x, w / w.sum(), (0.05, 0.95))  # one sort for both levels
    assert torch.equal(lo, _weighted_quantiles(x, w / w.sum(), (0.05,))[0]) and bool((lo <= hi).all())
