"""Tests of kdbirl.pipeline: KD-BIRL end to end on the paper's problems.

Figure 1 (METHODS.md section 9): 4x4 Gridworld, gamma 0.9, horizon 8,
``n = 30`` expert pairs, ``m = 1000`` training pairs from ``K = 100``
rewards, ``h = h' = 0.03``, cosine reward distance, uniform prior on
``[-1, 1]^2``, optimal agents. Figure 3: the nonparametric goal reward on
the same grid, with the family's defaults (see ``kdbirl.pipeline``).
"""
from __future__ import annotations

import math

import pytest
import torch

from kdbirl.demos import expert_demonstrations
from kdbirl.envs import gridworld_model, state_index
from kdbirl.methods import Problem, get_method
from kdbirl.metrics import wasserstein1
from kdbirl.pipeline import KDBIRL, KDBIRLMethod, KDBIRLSettings
from kdbirl.posterior import Posterior
from kdbirl.rewards import LinearReward, NonparametricReward

GRID, HORIZON, EXPERT_PAIRS = 4, 8, 30
EXPERT_SEED, TRAINING_SEED = 100, 0
"""The first seeds of an offline scan: over 30 (training, expert) seed pairs
(training 0-2, expert 100-109) the grid posterior mean's cosine with the true
beta ranged from 0.962 to 1.000 for both rewards. Thirty demonstrations do not
pin the direction for every draw (expert seed 1 with beta = [1, 1] gives 0.92)."""


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.double(), b.double(), dim=0))


@pytest.fixture(scope="module")
def figure1():
    """``beta -> (model, family, truth, expert, fitted likelihood, grid posterior)``, built once per beta."""
    cache: dict[tuple[float, float], tuple] = {}

    def build(beta: tuple[float, float]):
        if beta not in cache:
            model = gridworld_model(GRID, gamma=0.9)
            family = LinearReward(model)
            truth = torch.tensor(beta, dtype=torch.float64)
            expert = expert_demonstrations(model, family.rewards(truth), EXPERT_PAIRS, horizon=HORIZON,
                                           seed=EXPERT_SEED)
            kd = KDBIRL(model, family, horizon=HORIZON, inference="grid")
            grid = kd.fit(expert, seed=TRAINING_SEED, show_progress=False)
            cache[beta] = (model, family, truth, expert, kd.likelihood, grid)
        return cache[beta]

    return build


def refit(figure1, beta, *, seed: int = TRAINING_SEED, **settings) -> Posterior:
    """Another inference on the cached Figure 1 likelihood (``seed`` seeds the sampler)."""
    model, family, _, expert, likelihood, _ = figure1(beta)
    kd = KDBIRL(model, family, horizon=HORIZON, **settings)
    kd.likelihood = likelihood
    return kd.fit(expert, seed=seed, show_progress=False)


# ------------------------------------------------------------------ Figure 1


@pytest.mark.parametrize("beta", [(-1.0, 1.0), (1.0, 1.0)])
def test_figure1_grid_posterior_mean_points_along_the_true_beta(figure1, beta):
    _, _, truth, _, likelihood, grid = figure1(beta)
    assert (likelihood.num_training_rewards, likelihood.num_training_pairs) == (100, 1000)
    assert likelihood.state_bandwidth == likelihood.reward_bandwidth == 0.03
    assert grid.weights.shape == (101 * 101,) and cosine(grid.mean_params, truth) >= 0.95


@pytest.mark.slow
@pytest.mark.parametrize("beta", [(-1.0, 1.0), (1.0, 1.0)])
def test_figure1_nuts_mean_matches_truth_and_grid(figure1, beta):
    _, _, truth, _, _, grid = figure1(beta)
    nuts = refit(figure1, beta, inference="nuts")
    assert nuts.param_samples.shape == (1000, 2) and nuts.method == "kdbirl-nuts"
    assert cosine(nuts.mean_params, truth) >= 0.95
    assert cosine(nuts.mean_params, grid.mean_params) >= 0.98
    # a chain stuck near the zero reward would show as ESS nan or tens at most; R-hat needs two chains
    assert nuts.diagnostics["num_chains"] == 1 and math.isnan(nuts.diagnostics["r_hat_max"])
    assert nuts.diagnostics["ess_bulk_min"] > 30 and nuts.diagnostics["ess_tail_min"] > 30


@pytest.mark.parametrize("beta", [(-1.0, 1.0), (1.0, 1.0)])
def test_figure1_svi_full_rank_mean_is_within_0_1_of_the_grid_mean(figure1, beta):
    _, _, _, _, _, grid = figure1(beta)
    svi = refit(figure1, beta, inference="svi", svi_guide="mvn")
    assert float((svi.mean_params - grid.mean_params).norm()) <= 0.1
    assert cosine(svi.mean_params, grid.mean_params) >= 0.95
    assert len(svi.diagnostics["elbo"]) == svi.diagnostics["steps"]


@pytest.mark.slow
@pytest.mark.parametrize("inference, settings, seeds", [
    ("chees", {"num_chains": 16, "num_samples": 120, "warmup_steps": 120}, (0,)),  # the costly one, see bench_inference
    ("smc", {}, (0, 1, 2)),
])
def test_figure1_population_samplers_match_the_exact_grid_marginals(figure1, inference, settings, seeds):
    """W1 of each coordinate's marginal to the 101 x 101 grid posterior at most 0.03 (issue 11)."""
    _, _, truth, _, _, grid = figure1((-1.0, 1.0))
    for seed in seeds:
        posterior = refit(figure1, (-1.0, 1.0), inference=inference, seed=seed, **settings)
        assert posterior.method == f"kdbirl-{inference}"
        for j in range(2):
            w1 = wasserstein1(posterior.param_samples[:, j], grid.param_samples[:, j], None, grid.weights)
            assert w1 <= 0.03, (inference, seed, j, w1)
        assert cosine(posterior.mean_params, truth) >= 0.95


def test_chees_posterior_keeps_its_chains_and_smc_its_evidence(figure1):
    chees = refit(figure1, (1.0, 1.0), inference="chees", num_chains=8, num_samples=12, warmup_steps=12)
    assert chees.num_chains == 8 and chees.param_samples.shape == (8 * 12, 2)
    assert chees.chains().shape == (8, 12, 2) and len(chees.diagnostics["r_hat"]) == 2
    assert chees.diagnostics["gradient_evaluations"] == 8 * chees.diagnostics["leapfrog_steps"]
    smc = refit(figure1, (1.0, 1.0), inference="smc", num_samples=300)
    d = smc.diagnostics
    assert smc.num_chains == 1 and smc.param_samples.shape == (300, 2)
    assert d["temperatures"][0] == 0.0 and d["temperatures"][-1] == 1.0 and math.isfinite(d["log_evidence"])


def test_hmc_runs_through_the_pipeline_and_stays_in_the_prior_box(figure1):
    hmc = refit(figure1, (-1.0, 1.0), inference="hmc", num_samples=200, warmup_steps=200)
    _, family, truth, *_ = figure1((-1.0, 1.0))
    assert hmc.method == "kdbirl-hmc" and family.in_support(hmc.param_samples).all()
    assert cosine(hmc.mean_params, truth) >= 0.9


# ------------------------------------------------------------------ Figure 3


@pytest.mark.slow
def test_figure3_nonparametric_posterior_mean_peaks_at_the_target():
    model = gridworld_model(GRID, gamma=0.9)
    target = state_index(3, 3, GRID)
    reward = torch.zeros(model.n_states, dtype=torch.float64)
    reward[target] = 1.0
    expert = expert_demonstrations(model, reward, EXPERT_PAIRS, horizon=HORIZON, seed=0)
    kd = KDBIRL(model, NonparametricReward(model.n_states), horizon=HORIZON)  # the defaults: tempered SMC
    posterior = kd.fit(expert, seed=0, show_progress=False)
    mean = posterior.mean_reward
    others = torch.cat([mean[:target], mean[target + 1:]])
    assert posterior.method == "kdbirl-smc" and posterior.diagnostics["temperatures"][-1] == 1.0
    assert int(mean.argmax()) == target and float(mean[target] - others.max()) > 0.05
    nuts = KDBIRL(model, NonparametricReward(model.n_states), horizon=HORIZON, inference="nuts", num_samples=300,
                  warmup_steps=300)  # one setting away: the paper's sampler
    nuts.likelihood = kd.likelihood
    by_nuts = nuts.fit(expert, seed=0, show_progress=False)
    assert by_nuts.method == "kdbirl-nuts" and int(by_nuts.mean_reward.argmax()) == target
    assert by_nuts.diagnostics["divergences"] == 0


def test_nonparametric_family_gets_its_documented_defaults_unless_given():
    model = gridworld_model(GRID)
    kd = KDBIRL(model, NonparametricReward(model.n_states))
    assert (kd.training_rewards, kd.training_pairs, kd.reward_bandwidth) == (1000, 10000, 0.4)
    paper = KDBIRL(model, NonparametricReward(model.n_states), training_rewards=100, training_pairs=1000,
                   reward_bandwidth=0.03)
    assert (paper.training_rewards, paper.training_pairs, paper.reward_bandwidth) == (100, 1000, 0.03)
    linear = KDBIRL(model, LinearReward(model))
    assert (linear.training_rewards, linear.training_pairs, linear.reward_bandwidth) == (100, 1000, 0.03)


# ------------------------------------------------------------------ seeding, settings, harness


def small_problem() -> tuple:
    model = gridworld_model(3, gamma=0.9)
    family = LinearReward(model)
    expert = expert_demonstrations(model, family.rewards(torch.tensor([1.0, 0.5])), 12, horizon=6, seed=0)
    return model, family, expert


@pytest.mark.parametrize("inference, extra", [
    ("grid", {"grid_resolution": 21}),
    ("nuts", {"num_samples": 30, "warmup_steps": 30}),
    ("svi", {"svi_steps": 50, "num_samples": 30}),
    ("chees", {"num_chains": 8, "num_samples": 20, "warmup_steps": 20}),
    ("smc", {"num_samples": 100}),
])
def test_same_seed_same_posterior_and_different_seeds_differ(inference, extra):
    model, family, expert = small_problem()

    def fit(seed: int) -> Posterior:
        kd = KDBIRL(model, family, training_rewards=20, training_pairs=200, horizon=6, inference=inference, **extra)
        return kd.fit(expert, seed=seed, show_progress=False)

    a, b, c = fit(0), fit(0), fit(1)
    assert torch.equal(a.reward_samples, b.reward_samples)
    if a.weights is not None:
        assert torch.equal(a.weights, b.weights) and not torch.equal(a.weights, c.weights)
    else:
        assert not torch.equal(a.reward_samples, c.reward_samples)


@pytest.mark.parametrize("settings, field", [
    ({"inference": "magic"}, "inference"),
    ({"num_samples": 0}, "num_samples"),
    ({"reward_bandwidth": -0.1}, "reward_bandwidth"),
    ({"target_accept_prob": 1.5}, "target_accept_prob"),
    ({"init_strategy": "zeros"}, "init_strategy"),
    ({"svi_guide": "laplace"}, "svi_guide"),
    ({"grid_resolution": 1}, "grid_resolution"),
    ({"num_sampels": 10}, "num_sampels"),
    ({"inference": "chees", "num_chains": 1}, "num_chains"),
    ({"smc_target_ess": 1.0}, "smc_target_ess"),
    ({"smc_kernel": "nuts"}, "smc_kernel"),
])
def test_invalid_settings_raise_value_error_naming_the_field(settings, field):
    model, family, _ = small_problem()
    with pytest.raises(ValueError, match=field):
        KDBIRL(model, family, **settings)
    with pytest.raises(ValueError, match=field):
        KDBIRLMethod(settings)


def test_settings_object_and_keyword_settings_together_are_refused():
    model, family, _ = small_problem()
    with pytest.raises(ValueError, match="settings"):
        KDBIRL(model, family, settings=KDBIRLSettings(), inference="grid")


def test_the_harness_finds_kdbirl_and_its_training_set_size_comes_from_the_problem():
    model, family, expert = small_problem()
    problem = Problem(model, family, expert, horizon=6, training_pairs=150, training_rewards=15)
    method = get_method("kdbirl")({"inference": "grid", "grid_resolution": 11})
    posterior = method.fit(problem, seed=0, show_progress=False)
    assert method.name == "kdbirl" and posterior.method == "kdbirl-grid"
    assert (posterior.diagnostics["training_rewards"], posterior.diagnostics["training_pairs"]) == (15, 150)
    assert posterior.reward_samples.shape == (121, model.n_states)
