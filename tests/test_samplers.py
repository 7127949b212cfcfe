"""Tests of kdbirl.samplers: ChEES-HMC and adaptive tempered SMC on batched log densities.

Targets with known answers: a conjugate normal (closed-form posterior and
evidence), a banana and a two-mode mixture (exact on a fine grid), and the
paper's Figure 1 problem (exact grid posterior, Pyro NUTS alongside).
Tolerances are a few Monte Carlo standard errors.
"""
from __future__ import annotations

import math

import pyro.distributions as dist
import pytest
import torch

from kdbirl.inference import grid_posterior
from kdbirl.metrics import wasserstein1
from kdbirl.rewards import FeatureReward
from kdbirl.samplers import UnconstrainedTarget, sample_chees, sample_smc
from kdbirl.samplers.base import halton
from kdbirl.samplers.hmc import Metric, harmonic_mean_acceptance
from kdbirl.samplers.smc import next_increment, ess_fraction, systematic_resample

# ------------------------------------------------------------------ targets
# theta ~ N(0, I_2); y_1..y_3 ~ N(theta, SIGMA^2 I): the posterior is N(sum(y) / (n + SIGMA^2), SIGMA^2 / (n + SIGMA^2))
SIGMA = 0.5
OBS = torch.tensor([[0.9, -0.4], [1.3, -0.1], [0.6, -0.7]], dtype=torch.float64)


def gaussian_log_likelihood(theta: torch.Tensor) -> torch.Tensor:
    """``[B, 2] -> [B]`` (no normalising constant)."""
    return -0.5 * ((OBS - theta[..., None, :]) / SIGMA).square().sum((-1, -2))


def normal_prior(scale: float = 1.0, d: int = 2) -> dist.Distribution:
    return dist.Normal(torch.zeros(d, dtype=torch.float64), scale).to_event(1)


def conjugate_posterior() -> tuple[torch.Tensor, torch.Tensor, float]:
    """Mean ``[2]``, variance ``[2]`` and ``log int N(theta; 0, I) exp(log L(theta))``."""
    n, s2 = OBS.shape[0], SIGMA**2
    precision = n / s2 + 1.0
    b, c = OBS.sum(0) / s2, OBS.square().sum(0) / s2
    log_z = float((-0.5 * math.log(precision) + 0.5 * b.square() / precision - 0.5 * c).sum())
    return b / precision, torch.full((2,), 1 / precision, dtype=torch.float64), log_z


def banana_log_likelihood(theta: torch.Tensor) -> torch.Tensor:
    """A curved ridge: ``x ~ N(0, 1)``, ``y | x ~ N(x^2 - 1, 0.3^2)``."""
    x, y = theta[..., 0], theta[..., 1]
    return -0.5 * x.square() - 0.5 * ((y - x.square() + 1) / 0.3).square()


MODES, MODE_WEIGHT = (-2.5, 2.5), 0.3


def mixture_log_likelihood(theta: torch.Tensor) -> torch.Tensor:
    """Two well-separated modes on the first axis, weights 0.3 / 0.7, sd 0.4."""
    lo = math.log(MODE_WEIGHT) - 0.5 * ((theta - torch.tensor([MODES[0], 0.0], dtype=theta.dtype)) / 0.4).square().sum(-1)
    hi = math.log(1 - MODE_WEIGHT) - 0.5 * ((theta - torch.tensor([MODES[1], 0.0], dtype=theta.dtype)) / 0.4).square().sum(-1)
    return torch.logaddexp(lo, hi)




def boxed(low: float, high: float) -> tuple[FeatureReward, dist.Distribution]:
    """A 2-D family with box ``[low, high]^2`` and its uniform prior (what the grid integrates over)."""
    family = FeatureReward(torch.eye(2, dtype=torch.float64), low=low, high=high)
    return family, dist.Uniform(family.low.double(), family.high.double()).to_event(1)


def assert_moments_match(samples: torch.Tensor, ess: torch.Tensor, mean: torch.Tensor, var: torch.Tensor) -> None:
    """Mean within 4 MC standard errors; variance within 4 standard errors of a normal's sample variance."""
    flat = samples.reshape(-1, samples.shape[-1])
    assert ((flat.mean(0) - mean).abs() <= 4 * (var / ess).sqrt()).all(), (flat.mean(0), mean)
    assert ((flat.var(0) - var).abs() <= 4 * var * (2 / ess).sqrt()).all(), (flat.var(0), var)


# ------------------------------------------------------------------ pieces


def test_halton_is_the_base_2_van_der_corput_sequence():
    assert [halton(i) for i in range(1, 8)] == [0.5, 0.25, 0.75, 0.125, 0.625, 0.375, 0.875]


def test_box_target_matches_the_general_change_of_variables_and_its_gradients():
    family, prior = boxed(-1.0, 2.0)
    box = UnconstrainedTarget(gaussian_log_likelihood, prior)
    general = UnconstrainedTarget(gaussian_log_likelihood, prior)
    general.box, general.transform = None, torch.distributions.biject_to(prior.support)
    u = torch.randn(7, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 2
    a, b = box.evaluate(u, grad=True), general.evaluate(u, grad=True)
    # the box form drops the constant log prior density -log(area) (here log 9) with the Jacobian's log(area)
    assert torch.allclose(a.log_prior, b.log_prior, atol=1e-12)
    assert torch.allclose(a.log_likelihood, b.log_likelihood, atol=1e-12)
    assert torch.allclose(a.grad_log_target(0.4), b.grad_log_target(0.4), atol=1e-10)
    h = 1e-6 * torch.eye(2, dtype=torch.float64)
    numeric = torch.stack([(box.evaluate(u + h[j]).log_target(0.4) - box.evaluate(u - h[j]).log_target(0.4)) / 2e-6
                           for j in range(2)], -1)
    assert torch.allclose(a.grad_log_target(0.4), numeric, atol=1e-6)
    assert family.in_support(box.constrain(u)).all()


def test_dense_metric_momenta_have_covariance_the_mass_and_whiten_inverts_it():
    cov = torch.tensor([[2.0, 0.6], [0.6, 0.5]], dtype=torch.float64)
    metric = Metric(cov)
    p = metric.momentum(torch.Size([200000, 2]), torch.Generator().manual_seed(1))
    assert torch.allclose(torch.cov(p.T), torch.linalg.inv(cov), rtol=0.02, atol=0.01)
    x = torch.randn(5, 2, dtype=torch.float64)
    white = metric.whiten(x)
    assert torch.allclose(white.square().sum(-1), (x @ torch.linalg.inv(cov) * x).sum(-1), atol=1e-12)


def test_next_increment_hits_the_target_ess_and_takes_the_whole_step_when_it_can():
    ll = torch.randn(2000, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 20
    delta = next_increment(ll, 1.0, 0.5)
    assert 0 < delta < 1 and ess_fraction(delta * ll) == pytest.approx(0.5, abs=1e-6)
    assert next_increment(ll * 1e-4, 1.0, 0.5) == 1.0


def test_systematic_resampling_copies_each_particle_floor_or_ceil_of_n_times_its_weight():
    log_w = 2 * torch.randn(20, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    expected = 20 * torch.softmax(log_w, 0)
    for seed in range(5):
        counts = torch.bincount(systematic_resample(log_w, torch.Generator().manual_seed(seed)), minlength=20)
        assert counts.sum() == 20 and ((counts - expected).abs() < 1).all()


# ------------------------------------------------------------------ conjugate normal


@pytest.mark.parametrize("seed", [0, 1])
def test_chees_moments_match_the_conjugate_normal_posterior(seed):
    mean, var, _ = conjugate_posterior()
    res = sample_chees(gaussian_log_likelihood, normal_prior(), num_chains=32, num_samples=150, warmup_steps=150,
                       seed=seed, show_progress=False)
    d = res.diagnostics
    assert res.samples.shape == (32, 150, 2) and d["r_hat_max"] < 1.02 and d["divergences"] == 0
    assert_moments_match(res.samples, torch.tensor(d["ess_bulk"]), mean, var)
    assert d["gradient_evaluations"] == 32 * d["leapfrog_steps"] and 0.5 < d["accept_prob"] < 1.0


@pytest.mark.parametrize("kernel", ["hmc", "rwm"])
def test_smc_moments_and_log_evidence_match_the_conjugate_normal(kernel):
    mean, var, log_z = conjugate_posterior()
    for seed in (0, 1):
        res = sample_smc(gaussian_log_likelihood, normal_prior(), num_particles=1000, kernel=kernel, seed=seed,
                         show_progress=False)
        d = res.diagnostics
        # resampled particles are correlated through their ancestors: count them as half the particles
        assert_moments_match(res.samples, torch.full((2,), 500.0, dtype=torch.float64), mean, var)
        assert d["log_evidence"] == pytest.approx(log_z, abs=0.1)
        assert d["temperatures"][0] == 0.0 and d["temperatures"][-1] == 1.0
        assert all(b > a for a, b in zip(d["temperatures"], d["temperatures"][1:]))


# ------------------------------------------------------------------ banana and two modes


def test_both_samplers_match_the_banana_on_a_grid():
    family, prior = boxed(-4.0, 4.0)
    grid = grid_posterior(banana_log_likelihood, family, resolution=401)
    chees = sample_chees(banana_log_likelihood, prior, num_chains=32, num_samples=150, warmup_steps=150, seed=0,
                         show_progress=False)
    smc = sample_smc(banana_log_likelihood, prior, num_particles=2000, seed=0, show_progress=False)
    assert chees.diagnostics["r_hat_max"] < 1.05
    for res in (chees, smc):
        flat = res.samples.reshape(-1, 2)
        assert wasserstein1(flat, grid.points, None, grid.probs) < 0.05
    assert smc.diagnostics["log_evidence"] == pytest.approx(grid.log_evidence, abs=0.1)


def mixture_grid():
    family, prior = boxed(-6.0, 6.0)
    grid = grid_posterior(mixture_log_likelihood, family, resolution=601)
    return prior, float(grid.probs[grid.points[:, 0] < 0].sum()), grid


def test_smc_finds_both_modes_in_the_right_proportion():
    prior, low_mass, grid = mixture_grid()
    assert low_mass == pytest.approx(MODE_WEIGHT, abs=1e-3)
    for seed in (0, 1, 2):
        res = sample_smc(mixture_log_likelihood, prior, num_particles=1000, seed=seed, show_progress=False)
        assert float((res.samples[0, :, 0] < 0).double().mean()) == pytest.approx(low_mass, abs=0.05)
        assert res.diagnostics["log_evidence"] == pytest.approx(grid.log_evidence, abs=0.15)


def test_chees_reports_non_convergence_on_two_separated_modes():
    prior, _, _ = mixture_grid()
    for seed in (0, 1):
        res = sample_chees(mixture_log_likelihood, prior, num_chains=32, num_samples=100, warmup_steps=100,
                           seed=seed, show_progress=False)
        in_low = (res.samples[:, :, 0] < 0).double().mean(1)
        assert ((in_low == 0) | (in_low == 1)).all()  # no chain crosses between the modes ...
        assert 0 < float(in_low.mean()) < 1 and res.diagnostics["r_hat_max"] > 1.5  # ... and R-hat says so


def test_harmonic_mean_leaves_out_the_excluded_chains():
    accept = torch.tensor([0.9, 0.8, 1e-6, 0.0], dtype=torch.float64)
    excluded = torch.tensor([False, False, True, True])
    assert harmonic_mean_acceptance(accept, excluded) == pytest.approx(1 / ((1 / 0.9 + 1 / 0.8) / 2), rel=1e-12)
    assert harmonic_mean_acceptance(accept, torch.zeros(4, dtype=torch.bool)) == 0.0  # a chain at 0 sets it
    assert harmonic_mean_acceptance(accept, torch.ones(4, dtype=torch.bool)) == 0.0


def test_chees_leaves_out_chains_above_the_energy_error_threshold_in_warm_up():
    kwargs = dict(num_chains=8, num_samples=20, warmup_steps=40, seed=0, show_progress=False)
    stan = sample_chees(gaussian_log_likelihood, normal_prior(), max_energy_error=1000.0, **kwargs).diagnostics
    tight = sample_chees(gaussian_log_likelihood, normal_prior(), max_energy_error=0.01, **kwargs).diagnostics
    assert stan["warmup_excluded"] == stan["warmup_divergences"]  # 1000: the divergent chains only
    assert tight["warmup_excluded"] > tight["warmup_divergences"] and tight["max_energy_error"] == 0.01


# ------------------------------------------------------------------ seeding and bad settings


@pytest.mark.parametrize("sampler, kwargs", [
    (sample_chees, {"num_chains": 8, "num_samples": 20, "warmup_steps": 20}),
    (sample_smc, {"num_particles": 100, "kernel": "hmc"}),
    (sample_smc, {"num_particles": 100, "kernel": "rwm"}),
], ids=["chees", "smc-hmc", "smc-rwm"])
def test_same_seed_same_samples_and_different_seeds_differ(sampler, kwargs):
    a, b, c = (sampler(gaussian_log_likelihood, normal_prior(), seed=s, show_progress=False, **kwargs).samples
               for s in (3, 3, 4))
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("kwargs, name", [
    ({"num_chains": 0}, "num_chains"),
    ({"num_chains": 1}, "num_chains"),
    ({"target_accept": 1.0}, "target_accept"),
    ({"target_accept": 0.0}, "target_accept"),
    ({"num_chains": 6, "num_superchains": 4}, "num_superchains"),
    ({"initial_positions": torch.zeros(3, 2)}, "initial_positions"),
    ({"max_energy_error": 0.0}, "max_energy_error"),
])
def test_chees_bad_settings_raise_value_error_naming_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}: "):
        sample_chees(gaussian_log_likelihood, normal_prior(), show_progress=False, **{"num_chains": 8, **kwargs})


@pytest.mark.parametrize("kwargs, name", [
    ({"num_particles": 0}, "num_particles"),
    ({"target_ess": 1.5}, "target_ess"),
    ({"kernel": "nuts"}, "kernel"),
])
def test_smc_bad_settings_raise_value_error_naming_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}: "):
        sample_smc(gaussian_log_likelihood, normal_prior(), show_progress=False, **kwargs)


@pytest.mark.parametrize("sampler", [sample_chees, sample_smc])
@pytest.mark.parametrize("log_density, what", [
    (lambda theta: gaussian_log_likelihood(theta)[:, None], "shape"),
    (lambda theta: gaussian_log_likelihood(theta).sum(), "shape"),
    (lambda theta: gaussian_log_likelihood(theta) * math.nan, "NaN"),
])
def test_a_log_density_with_the_wrong_shape_or_nan_at_the_start_is_rejected(sampler, log_density, what):
    with pytest.raises(ValueError, match=f"^log_density: .*{'shape' if what == 'shape' else 'NaN'}"):
        sampler(log_density, normal_prior(), seed=0, show_progress=False)


def test_a_prior_that_is_not_over_vectors_is_rejected():
    with pytest.raises(ValueError, match="^prior: "):
        sample_smc(gaussian_log_likelihood, dist.Normal(torch.zeros(()), 1.0), show_progress=False)
