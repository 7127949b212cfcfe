"""Tests of kdbirl.inference: the Pyro model, its potential, NUTS/HMC, SVI and the grid.

Samplers are checked against posteriors known in closed form (a conjugate
normal-normal model) or exactly on a grid, with tolerances of a few Monte
Carlo standard errors (``sd / sqrt(ESS)``).
"""
from __future__ import annotations

import math

import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro.infer.mcmc.util import initialize_model

from kdbirl import inference
from kdbirl.envs import gridworld_model
from kdbirl.inference import (
    FactorModel,
    direct_potential,
    grid_posterior,
    make_model,
    prior_distribution,
    resample_grid,
    run_mcmc,
    run_svi,
)
from kdbirl.rewards import FeatureReward, LinearReward, NonparametricReward

# ------------------------------------------------------------------ a conjugate model
# theta ~ N(0, I_2); y_1..y_n ~ N(theta, SIGMA^2 I): posterior N(sum(y) / (n + SIGMA^2), SIGMA^2 / (n + SIGMA^2))
PRIOR_SCALE, SIGMA = 1.0, 0.5
OBS = torch.tensor([[0.9, -0.4], [1.3, -0.1], [0.6, -0.7]], dtype=torch.float64)


def gaussian_log_likelihood(theta: torch.Tensor) -> torch.Tensor:
    """``[..., 2] -> [...]``: the Gaussian log-likelihood of ``OBS`` (up to a constant)."""
    return -0.5 * ((OBS - theta[..., None, :]) / SIGMA).square().sum((-1, -2))


def conjugate_posterior() -> tuple[torch.Tensor, torch.Tensor]:
    n, s2 = OBS.shape[0], SIGMA**2
    precision = n / s2 + 1 / PRIOR_SCALE**2
    return OBS.sum(0) / s2 / precision, torch.full((2,), 1 / precision, dtype=torch.float64)


def conjugate_model() -> FactorModel:
    prior = dist.Normal(torch.zeros(2, dtype=torch.float64), PRIOR_SCALE).to_event(1)
    return make_model(gaussian_log_likelihood, prior)


def box_model() -> tuple[FactorModel, FeatureReward]:
    """The same Gaussian likelihood under the uniform box prior [-1, 1]^2 (posterior truncated)."""
    family = FeatureReward(torch.eye(2, dtype=torch.float64))
    return make_model(gaussian_log_likelihood, prior_distribution(family)), family


def assert_moments_match(samples: torch.Tensor, ess: list[float], mean: torch.Tensor, var: torch.Tensor) -> None:
    """Mean within 4 MC standard errors; variance within 4 standard errors of a normal's sample variance."""
    flat = samples.reshape(-1, samples.shape[-1])
    n_eff = torch.tensor(ess, dtype=torch.float64)
    assert ((flat.mean(0) - mean).abs() <= 4 * (var / n_eff).sqrt()).all(), (flat.mean(0), mean)
    assert ((flat.var(0) - var).abs() <= 4 * var * (2 / n_eff).sqrt()).all(), (flat.var(0), var)


# ------------------------------------------------------------------ the model and its potential


def test_make_model_keeps_prior_and_likelihood_and_samples_theta():
    model = conjugate_model()
    trace = pyro.poutine.trace(model).get_trace()
    theta = trace.nodes["theta"]["value"]
    trace.compute_log_prob()
    assert isinstance(model, FactorModel) and theta.shape == (2,)
    assert torch.allclose(trace.nodes["ckde_log_likelihood"]["log_prob"], gaussian_log_likelihood(theta))
    assert torch.allclose(trace.nodes["theta"]["log_prob"], model.prior.log_prob(theta))


@pytest.mark.parametrize("which", ["box", "gaussian"])
def test_direct_potential_equals_pyros_traced_potential(which):
    model = box_model()[0] if which == "box" else conjugate_model()
    _, pyro_potential, transforms, _ = initialize_model(model)
    potential = direct_potential(model, transforms["theta"])
    gen = torch.Generator().manual_seed(0)
    for u in 3 * torch.randn(20, 2, dtype=torch.float64, generator=gen):
        assert float(potential({"theta": u})) == pytest.approx(float(pyro_potential({"theta": u})), rel=1e-12, abs=1e-12)


def test_direct_potential_follows_another_transform_of_the_box():
    model, _ = box_model()  # [-1, 1]^2, so theta = tanh(u) is a bijection onto the box
    transforms = torch.distributions.transforms
    transform = transforms.IndependentTransform(transforms.TanhTransform(), 1).inv
    _, pyro_potential, _, _ = initialize_model(model, transforms={"theta": transform})
    potential = direct_potential(model, transform)
    for u in torch.tensor([[0.3, -1.2], [2.0, 0.1]], dtype=torch.float64):
        assert float(potential({"theta": u})) == pytest.approx(float(pyro_potential({"theta": u})), rel=1e-12)


def test_direct_potential_gives_infinite_energy_with_zero_gradient_for_nan():
    model, _ = box_model()
    _, _, transforms, _ = initialize_model(model)
    u = torch.tensor([math.nan, 0.0], dtype=torch.float64, requires_grad=True)
    energy = direct_potential(model, transforms["theta"])({"theta": u})
    (grad,) = torch.autograd.grad(energy, u)
    assert energy.item() == math.inf and torch.equal(grad, torch.zeros(2, dtype=torch.float64))


# ------------------------------------------------------------------ MCMC


def test_nuts_moments_match_the_conjugate_normal_posterior():
    mean, var = conjugate_posterior()
    res = run_mcmc(conjugate_model(), num_samples=1000, warmup_steps=300, seed=0, show_progress=False)
    assert res.samples.shape == (1, 1000, 2) and res.diagnostics["potential"] == "direct"
    assert res.diagnostics["divergences"] == 0
    assert_moments_match(res.samples, res.diagnostics["ess_bulk"], mean, var)


def test_nuts_on_the_box_prior_matches_the_exact_grid_posterior():
    model, family = box_model()
    grid = grid_posterior(gaussian_log_likelihood, family, resolution=401)
    res = run_mcmc(model, num_samples=1000, warmup_steps=300, full_mass=True, seed=1, show_progress=False)
    assert_moments_match(res.samples, res.diagnostics["ess_bulk"], grid.mean, grid.std.square())


def test_hmc_moments_match_the_conjugate_normal_posterior():
    mean, var = conjugate_posterior()
    res = run_mcmc(conjugate_model(), kernel="hmc", num_samples=800, warmup_steps=300, step_size=0.1, num_steps=10,
                   seed=0, show_progress=False)
    assert res.diagnostics["kernel"] == "hmc" and res.diagnostics["accept_prob"] > 0.6
    assert_moments_match(res.samples, res.diagnostics["ess_bulk"], mean, var)


def test_pyro_potential_gives_the_same_posterior_as_the_direct_one():
    mean, var = conjugate_posterior()
    res = run_mcmc(conjugate_model(), potential="pyro", num_samples=600, warmup_steps=200, seed=2, show_progress=False)
    assert res.diagnostics["potential"] == "pyro"
    assert_moments_match(res.samples, res.diagnostics["ess_bulk"], mean, var)


@pytest.mark.parametrize("run, kwargs", [
    (run_mcmc, {"num_samples": 50, "warmup_steps": 50}),
    (run_mcmc, {"kernel": "hmc", "num_samples": 50, "warmup_steps": 50}),
    (run_svi, {"num_steps": 100, "num_samples": 50}),
], ids=["nuts", "hmc", "svi"])
def test_same_seed_same_samples_and_different_seeds_differ(run, kwargs):
    a, b, c = (run(conjugate_model(), seed=seed, show_progress=False, **kwargs).samples for seed in (3, 3, 4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_chains_run_one_after_another_each_seeded_seed_plus_chain():
    kw = dict(num_samples=40, warmup_steps=40, show_progress=False)
    two = run_mcmc(conjugate_model(), num_chains=2, seed=5, **kw)
    second_alone = run_mcmc(conjugate_model(), num_chains=1, seed=6, **kw)
    assert two.samples.shape == (2, 40, 2) and len(two.diagnostics["r_hat"]) == 2
    assert torch.equal(two.samples[1], second_alone.samples[0])


def test_mcmc_leaves_the_users_param_store_and_thread_count_alone():
    pyro.param("user_weight", torch.tensor(3.0))
    threads = torch.get_num_threads()
    run_mcmc(conjugate_model(), num_samples=20, warmup_steps=20, seed=0, show_progress=False)
    assert list(pyro.get_param_store().keys()) == ["user_weight"]
    assert pyro.param("user_weight").item() == 3.0 and torch.get_num_threads() == threads


def test_a_chain_that_never_moves_is_reported_as_stuck():
    # on the Figure 1 problem a chain that ends warm-up next to the zero reward can reject every proposal
    moving, stuck = {"accept": 0.9}, {"accept": 0.0}
    with pytest.warns(RuntimeWarning, match="chain 1: acceptance rate 0.000"):
        inference._warn_stuck([moving, stuck])


@pytest.mark.filterwarnings("ignore:`torch.jit.trace` is deprecated:DeprecationWarning")
def test_jit_compile_runs_on_pyros_potential_and_gives_a_close_answer():
    mean, var = conjugate_posterior()
    res = run_mcmc(conjugate_model(), jit_compile=True, num_samples=600, warmup_steps=200, seed=0, show_progress=False)
    assert res.diagnostics["potential"] == "pyro" and res.diagnostics["jit_compile"] is True
    assert_moments_match(res.samples, res.diagnostics["ess_bulk"], mean, var)


def test_direct_potential_needs_a_factor_model_and_no_jit():
    def plain_model():
        return pyro.sample("theta", dist.Normal(torch.zeros(2), 1.0).to_event(1))

    with pytest.raises(ValueError, match="potential"):
        run_mcmc(plain_model, potential="direct", num_samples=5, warmup_steps=5, show_progress=False)
    with pytest.raises(ValueError, match="potential"):
        run_mcmc(conjugate_model(), potential="direct", jit_compile=True, num_samples=5, warmup_steps=5,
                 show_progress=False)
    res = run_mcmc(plain_model, num_samples=5, warmup_steps=5, show_progress=False)  # auto falls back to Pyro's
    assert res.diagnostics["potential"] == "pyro"


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"kernel": "gibbs"}, "kernel"),
        ({"init_strategy": "zeros"}, "init_strategy"),
        ({"potential": "fast"}, "potential"),
        ({"num_samples": 0}, "num_samples"),
        ({"target_accept_prob": 1.0}, "target_accept_prob"),
        ({"seed": -1}, "seed"),
        ({"max_tree_depth": 0}, "max_tree_depth"),
    ],
)
def test_invalid_mcmc_arguments_raise_value_error_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        run_mcmc(conjugate_model(), show_progress=False, **kwargs)


# ------------------------------------------------------------------ SVI


def test_svi_full_rank_guide_matches_the_conjugate_posterior():
    mean, var = conjugate_posterior()
    res = run_svi(conjugate_model(), guide="mvn", seed=0, show_progress=False)
    flat = res.samples.reshape(-1, 2)
    assert res.samples.shape == (1, 1000, 2) and res.diagnostics["steps"] == len(res.diagnostics["elbo"])
    assert torch.allclose(flat.mean(0), mean, atol=0.08) and torch.allclose(flat.var(0), var, rtol=0.3)


@pytest.mark.parametrize("guide", ["normal", "flow"])
def test_svi_mean_field_and_flow_guides_find_the_posterior_mean(guide):
    mean, _ = conjugate_posterior()
    res = run_svi(conjugate_model(), guide=guide, num_steps=1500, num_samples=500, seed=0, show_progress=False)
    assert torch.allclose(res.samples.reshape(-1, 2).mean(0).double(), mean, atol=0.15)


def test_svi_draws_stay_inside_the_box_prior():
    model, family = box_model()
    res = run_svi(model, num_steps=300, seed=0, show_progress=False)
    assert family.in_support(res.samples.reshape(-1, 2)).all()


def test_svi_runs_share_no_parameters_and_keep_the_users_param_store():
    pyro.param("user_weight", torch.tensor(2.0))
    kw = dict(num_steps=150, num_samples=50, seed=0, show_progress=False)
    first = run_svi(conjugate_model(), **kw)
    second = run_svi(conjugate_model(), **kw)
    # had the second run started from the first run's fitted guide, its ELBO trace would differ
    assert first.diagnostics["elbo"] == second.diagnostics["elbo"]
    assert torch.equal(first.samples, second.samples)
    assert list(pyro.get_param_store().keys()) == ["user_weight"] and pyro.param("user_weight").item() == 2.0


def test_svi_stops_early_once_the_loss_settles():
    res = run_svi(conjugate_model(), num_steps=5000, convergence_window=100, seed=0, show_progress=False)
    assert res.diagnostics["converged"] and res.diagnostics["steps"] < 5000


@pytest.mark.parametrize(
    "kwargs, name", [({"guide": "laplace"}, "guide"), ({"num_steps": 0}, "num_steps"), ({"lr": 0.0}, "lr")]
)
def test_invalid_svi_arguments_raise_value_error_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        run_svi(conjugate_model(), show_progress=False, **kwargs)


# ------------------------------------------------------------------ grid


def test_grid_posterior_matches_the_truncated_gaussian_in_closed_form():
    _, family = box_model()
    grid = grid_posterior(gaussian_log_likelihood, family, resolution=401)
    # the uniform box prior leaves the Gaussian likelihood's normal N(mean(y), SIGMA^2 / n), truncated to [-1, 1]
    m, s = OBS.mean(0), SIGMA / math.sqrt(OBS.shape[0])
    alpha, beta = (-1 - m) / s, (1 - m) / s
    normal = torch.distributions.Normal(0.0, 1.0)
    pdf = lambda z: normal.log_prob(z).exp()  # noqa: E731
    mass = normal.cdf(beta) - normal.cdf(alpha)
    truncated_mean = m + s * (pdf(alpha) - pdf(beta)) / mass
    # second order: the cut-off at the box face x = 1 costs no O(step) bias
    assert torch.allclose(grid.mean, truncated_mean, atol=1e-4)
    assert grid.probs.sum().item() == pytest.approx(1.0) and grid.grid().shape == (401, 401)


def test_grid_posterior_refuses_more_than_three_parameters():
    family = NonparametricReward(4)
    with pytest.raises(ValueError, match="family.dim: got 4"):
        grid_posterior(lambda t: t.sum(-1), family)


def test_resample_grid_is_seeded():
    family = LinearReward(gridworld_model(3))
    grid = grid_posterior(lambda t: -(t - 0.3).square().sum(-1) / 0.1, family, resolution=21)
    a, b, c = resample_grid(grid, 100, seed=0), resample_grid(grid, 100, seed=0), resample_grid(grid, 100, seed=1)
    assert a.shape == (100, 2) and torch.equal(a, b) and not torch.equal(a, c)


def test_prior_distribution_rejects_unknown_prior():
    with pytest.raises(ValueError, match="prior"):
        prior_distribution(LinearReward(gridworld_model(3)), "laplace")
