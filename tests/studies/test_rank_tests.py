"""SBC machinery on a conjugate normal model: exact posteriors pass, too-narrow
or biased ones fail, and MCMC-like chains pass only when thinned by their ESS."""
import math

import pytest
import torch

from kdbirl.posterior import Posterior
from kdbirl.studies.rank_tests import (
    binomial_band,
    chi_square_sf,
    chi_square_test,
    coverage_from_ranks,
    default_bins,
    ecdf_test,
    mean_resultant_length,
)
from kdbirl.studies.sbc import posterior_draws, ranks_with_ties

L = 99
N_OBS = 5


def conjugate_ranks(sims: int, seed: int, *, std_factor: float = 1.0, bias_sd: float = 0.0, rho: float = 0.0,
                    thin: bool = True) -> torch.Tensor:
    """Ranks of theta ~ N(0, 1), y_i ~ N(theta, 1) (i = 1..5) among draws of the
    exact posterior N(sum y / 6, 1 / 6), optionally distorted.

    ``rho > 0`` draws an AR(1) chain of 2000 steps with the exact posterior
    as its stationary law (thinned by its ESS); with ``thin=False`` only the
    chain's first L steps are kept, the draws a naive user would take.
    """
    g = torch.Generator().manual_seed(seed)
    theta = torch.randn(sims, dtype=torch.float64, generator=g)
    y = theta[:, None] + torch.randn(sims, N_OBS, dtype=torch.float64, generator=g)
    mean, sd = y.sum(1) / (N_OBS + 1), (1.0 / (N_OBS + 1)) ** 0.5
    if rho > 0:
        steps = 2000
        noise = torch.randn(sims, steps, dtype=torch.float64, generator=g) * math.sqrt(1 - rho**2)
        z = torch.empty(sims, steps, dtype=torch.float64)
        z[:, 0] = torch.randn(sims, dtype=torch.float64, generator=g)
        for t in range(1, steps):
            z[:, t] = rho * z[:, t - 1] + noise[:, t]
        samples = mean[:, None] + sd * z
        if not thin:
            samples = samples[:, :L]
    else:
        noise = torch.randn(sims, 1000, dtype=torch.float64, generator=g)
        samples = mean[:, None] + bias_sd * sd + std_factor * sd * noise
    ranks = []
    for i in range(sims):
        post = Posterior("toy", samples[i, :, None], param_samples=samples[i, :, None])
        draws = posterior_draws(post, L, g)
        ranks.append(int(ranks_with_ties(theta[i:i + 1], draws.params, g)[0]))
    return torch.tensor(ranks)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_conjugate_posterior_passes(seed):
    ranks = conjugate_ranks(300, seed)
    assert chi_square_test(ranks, L).p_value > 0.001
    assert ecdf_test(ranks, L, seed=seed).p_value > 0.001
    cov = coverage_from_ranks(ranks, L)
    assert abs(cov["0.9"] - 0.9) < 4 * math.sqrt(0.09 / 300)


@pytest.mark.parametrize("distortion", [{"std_factor": 0.5}, {"bias_sd": 1.0}, {"std_factor": 2.0}])
def test_too_narrow_biased_or_too_wide_posterior_fails(distortion):
    ranks = conjugate_ranks(300, 7, **distortion)
    assert chi_square_test(ranks, L).p_value < 1e-4
    ecdf = ecdf_test(ranks, L)
    assert not ecdf.inside and ecdf.p_value < 0.01


def test_too_narrow_posterior_undercovers_and_wide_overcovers():
    narrow = coverage_from_ranks(conjugate_ranks(300, 3, std_factor=0.5), L)["0.9"]
    wide = coverage_from_ranks(conjugate_ranks(300, 3, std_factor=2.0), L)["0.9"]
    assert narrow < 0.7 and wide > 0.98


def test_correlated_chain_passes_only_when_thinned_by_its_ess():
    thinned = conjugate_ranks(150, 11, rho=0.98, thin=True)
    raw = conjugate_ranks(150, 11, rho=0.98, thin=False)
    assert chi_square_test(thinned, L).p_value > 0.001
    assert chi_square_test(raw, L).p_value < 1e-4


def test_ties_are_broken_at_random_so_a_discrete_quantity_keeps_uniform_ranks():
    # truth and draws uniform on 3 atoms: without tie-breaking ranks pile on multiples of L/3
    g = torch.Generator().manual_seed(0)
    truth = torch.randint(0, 3, (400,), generator=g).double()
    draws = torch.randint(0, 3, (L, 400), generator=g).double()
    ranks = ranks_with_ties(truth, draws, g)
    assert chi_square_test(ranks, L).p_value > 0.001
    below_only = (draws < truth).sum(0)
    assert chi_square_test(below_only, L).p_value < 1e-6


def test_chi_square_tail_matches_known_quantiles():
    assert chi_square_sf(3.841458820694124, 1) == pytest.approx(0.05, abs=1e-9)
    assert chi_square_sf(16.918977604620448, 9) == pytest.approx(0.05, abs=1e-9)


def test_ecdf_band_has_its_simultaneous_level_under_uniform_ranks():
    g = torch.Generator().manual_seed(5)
    outside = 0
    for rep in range(150):
        ranks = torch.randint(0, L + 1, (60,), generator=g)
        outside += not ecdf_test(ranks, L, simulations=400, seed=100 + rep).inside
    assert 0.005 <= outside / 150 <= 0.12  # nominal 0.05; binomial sd 0.018


def test_coverage_from_uniform_rank_values_is_exact():
    ranks = torch.arange(L + 1)  # each rank once: the uniform law itself
    assert coverage_from_ranks(ranks, L) == {"0.5": 0.5, "0.8": 0.8, "0.9": 0.9, "0.95": 0.95}


def test_mean_resultant_length_is_one_for_a_point_and_small_for_a_uniform_direction():
    assert float(mean_resultant_length(torch.full((50,), 1.3))) == pytest.approx(1.0)
    uniform = torch.linspace(-math.pi, math.pi, 1001, dtype=torch.float64)[:-1]
    assert float(mean_resultant_length(uniform)) < 1e-9


def test_bins_and_bands():
    assert default_bins(200, 99) == 20 and default_bins(30, 99) == 5
    lo, hi = binomial_band(200, 10, 0.99)
    assert lo < 20 < hi and lo >= 8 and hi <= 32


@pytest.mark.parametrize("bad", [dict(ranks=torch.tensor([0, 100]), num_draws=99), dict(ranks=torch.tensor([]), num_draws=99)])
def test_ranks_outside_range_or_empty_raise(bad):
    with pytest.raises(ValueError, match="ranks"):
        chi_square_test(**bad)


def test_bins_must_divide_the_rank_values():
    with pytest.raises(ValueError, match="bins"):
        chi_square_test(torch.tensor([1, 2, 3]), 99, bins=7)
