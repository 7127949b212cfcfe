"""kdbirl.diagnostics: R-hat, bulk/tail ESS and nested R-hat against known values and ArviZ."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from kdbirl.diagnostics import (
    DIAGNOSTIC_KEYS, chain_diagnostics, ess_bulk, ess_tail, r_hat, r_hat_nested, seconds_per_ess,
)


def ar1(C: int, N: int, d: int, phi: float, seed: int = 0) -> torch.Tensor:
    """Stationary AR(1) chains ``[C, N, d]``; the integrated autocorrelation time is ``(1 + phi) / (1 - phi)``."""
    g = torch.Generator().manual_seed(seed)
    e = torch.randn(C, N, d, generator=g, dtype=torch.float64)
    x = torch.empty_like(e)
    x[:, 0] = e[:, 0] / math.sqrt(1 - phi ** 2)
    for t in range(1, N):
        x[:, t] = phi * x[:, t - 1] + e[:, t]
    return x


def lcg_chains(C: int, N: int, d: int, phi: float, shift: float) -> np.ndarray:
    """Chains from integer arithmetic only, identical on every platform and library version."""
    k = np.arange(C * N * d, dtype=np.int64)
    u = ((k * 1103515245 + 12345) % 2 ** 31) / 2 ** 31
    e = (u.reshape(C, N, d) - 0.5) * np.sqrt(12)
    x = np.zeros_like(e)
    x[:, 0] = e[:, 0]
    for t in range(1, N):
        x[:, t] = phi * x[:, t - 1] + e[:, t]
    return x + shift * np.arange(C)[:, None, None]


@pytest.mark.parametrize("phi", [0.5, 0.9, -0.5])
def test_ess_of_ar1_chains_matches_the_autocorrelation_time(phi):
    x = ar1(4, 4000, 2, phi)
    expected = 4 * 4000 * (1 - phi) / (1 + phi)
    assert torch.allclose(ess_bulk(x), torch.full((2,), expected, dtype=torch.float64), rtol=0.15)
    assert bool((ess_tail(x) > 0.2 * min(expected, 4 * 4000)).all())
    assert bool((r_hat(x) < 1.01).all())


def test_iid_chains_have_r_hat_one_and_ess_near_the_draw_count():
    x = torch.randn(4, 1000, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    assert bool(((r_hat(x) - 1).abs() < 0.01).all())
    assert torch.allclose(ess_bulk(x), torch.full((3,), 4000.0, dtype=torch.float64), rtol=0.15)
    assert torch.allclose(ess_tail(x), torch.full((3,), 4000.0, dtype=torch.float64), rtol=0.25)


def test_shifted_chains_have_large_r_hat_and_nested_r_hat_sees_superchains():
    x = ar1(4, 500, 1, 0.3) + torch.tensor([0.0, 0.0, 3.0, 3.0]).reshape(4, 1, 1)
    assert float(r_hat(x)[0]) > 1.5
    # chains 0, 1 and 2, 3 agree within their superchain, the superchains disagree
    assert float(r_hat_nested(x, [0, 0, 1, 1])[0]) > 1.5
    assert float(r_hat_nested(x, [0, 1, 0, 1])[0]) < 1.01


def test_shapes_numpy_input_and_undefined_cases():
    x = ar1(2, 200, 1, 0.2)
    assert r_hat(x[..., 0]).shape == () and ess_bulk(x).shape == (1,)
    assert float(ess_bulk(x.numpy()[..., 0])) == float(ess_bulk(x)[0])
    assert bool(torch.isnan(r_hat(x[:1])).all())  # one chain: no R-hat
    assert bool(torch.isnan(ess_bulk(x[:, :3])).all())  # under four draws
    const = torch.cat([x, torch.full((2, 200, 1), 2.5, dtype=torch.float64)], dim=2)
    assert float(ess_bulk(const)[1]) == 400.0 and math.isnan(float(r_hat(const)[1]))
    broken = x.clone()
    broken[1, 7, 0] = math.nan
    assert math.isnan(float(ess_bulk(broken)[0])) and math.isnan(float(r_hat(broken)[0]))


def test_bad_input_raises_one_value_error_naming_the_argument():
    with pytest.raises(ValueError, match="samples: got shape \\(5,\\)"):
        ess_bulk(torch.zeros(5))
    with pytest.raises(ValueError, match="superchains"):
        r_hat_nested(torch.zeros(3, 10), [0, 0, 1])
    with pytest.raises(ValueError, match="superchains"):
        r_hat_nested(torch.zeros(4, 10), [0, 0, 0, 0])
    with pytest.raises(ValueError, match="probs"):
        ess_tail(torch.zeros(2, 10), (0.5, 1.5))
    with pytest.raises(ValueError, match="seconds"):
        seconds_per_ess(-1.0, 5.0)


def test_seconds_per_ess_is_infinite_for_zero_ess():
    assert seconds_per_ess(10.0, torch.tensor([20.0, 5.0])) == 2.0
    assert seconds_per_ess(10.0, 0.0) == math.inf
    assert math.isnan(seconds_per_ess(10.0, [3.0, math.nan]))


def test_chain_diagnostics_vocabulary():
    x = ar1(3, 300, 2, 0.5)
    d = chain_diagnostics(x, seconds=6.0, divergences=2, accept_prob=0.8, superchains=None)
    assert set(DIAGNOSTIC_KEYS) <= set(d)
    assert (d["num_chains"], d["num_samples"], d["divergences"], d["accept_prob"]) == (3, 300, 2, 0.8)
    assert d["ess_bulk"] == ess_bulk(x).tolist() and d["r_hat_max"] == max(r_hat(x).tolist())
    assert d["seconds_per_ess"] == pytest.approx(6.0 / min(d["ess_bulk"]))
    assert "r_hat_nested" not in d
    mh = chain_diagnostics(ar1(4, 100, 1, 0.5), seconds=1.0, superchains=[0, 1, 0, 1])
    assert mh["divergences"] is None and mh["accept_prob"] is None and len(mh["r_hat_nested"]) == 1


def test_agrees_with_reference_numbers_computed_with_arviz():
    # Computed once with arviz 0.23.4 (az.ess bulk/tail, az.rhat rank) and
    # arviz-stats 0.8.0 (array_stats.rhat_nested, superchain_ids [0, 0, 1, 1])
    # on lcg_chains(4, 50, 2, 0.7, 0.3); this check runs without ArviZ.
    x = lcg_chains(4, 50, 2, 0.7, 0.3)
    np.testing.assert_allclose(ess_bulk(x).numpy(), [21.6529408, 29.63510236], rtol=1e-6)
    np.testing.assert_allclose(ess_tail(x).numpy(), [22.39175094, 84.37713964], rtol=1e-6)
    np.testing.assert_allclose(r_hat(x).numpy(), [1.14793941, 1.07150615], rtol=1e-6)
    np.testing.assert_allclose(r_hat_nested(x, [0, 0, 1, 1]).numpy(), [1.04790458, 1.03420976], rtol=1e-6)


def test_equals_arviz():
    az = pytest.importorskip("arviz")
    rng = np.random.default_rng(3)
    cases = [
        ar1(4, 1001, 2, 0.9).numpy(),  # odd draw count: the split drops the middle draw
        ar1(1, 100, 2, 0.3).numpy(),  # one chain
        rng.integers(0, 4, size=(3, 201, 2)).astype(float),  # ties
        np.repeat(rng.normal(size=(4, 30, 2)), 7, axis=1),  # sticky, like Metropolis chains
        lcg_chains(4, 300, 2, 0.5, 1.0),  # shifted means
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for x in cases:
            ds = az.convert_to_dataset(x)
            np.testing.assert_allclose(ess_bulk(x).numpy(), az.ess(ds, method="bulk")["x"].values, rtol=1e-6)
            np.testing.assert_allclose(ess_tail(x).numpy(), az.ess(ds, method="tail")["x"].values, rtol=1e-6)
            np.testing.assert_allclose(r_hat(x).numpy(), az.rhat(ds, method="rank")["x"].values, rtol=1e-6)


def test_nested_r_hat_equals_arviz_stats():
    base = pytest.importorskip("arviz_stats.base")
    ids = np.array([0, 1, 2, 0, 1, 2])
    for x in (ar1(6, 41, 2, 0.6).numpy(), lcg_chains(6, 20, 2, 0.2, 0.5)):
        expected = [base.array_stats.rhat_nested(x[:, :, j], superchain_ids=ids) for j in range(2)]
        np.testing.assert_allclose(r_hat_nested(x, ids).numpy(), expected, rtol=1e-6)
