"""The sampled exact reference (``sampled_reference_posterior``): the grid's posterior where both
apply, a harness record beyond 3 parameters, and one ValueError per bad input (issue 27 item 5)."""
from __future__ import annotations

import math
import warnings

import pytest
import torch

from kdbirl import LinearReward, expert_demonstrations
from kdbirl import harness
from kdbirl.config import parse_config
from kdbirl.envs import gridworld_model
from kdbirl.metrics.reference import reference_posterior, sampled_reference_posterior

MODEL = gridworld_model(6)
FAMILY = LinearReward(MODEL)


def _expert(beta, agent="optimal", n=12, seed=0):
    return expert_demonstrations(MODEL, FAMILY.rewards(torch.tensor(beta, dtype=torch.float64)), n, horizon=12,
                                 agent=agent, alpha=5.0, seed=seed)


@pytest.mark.parametrize("agent,beta", [("optimal", [0.5, 1.0]), ("optimal", [-1.0, 0.3]), ("boltzmann", [0.8, -0.4])])
def test_the_sampled_reference_is_the_grid_posterior(agent, beta) -> None:
    expert = _expert(beta, agent)
    grid = reference_posterior(MODEL, FAMILY, expert, agent=agent, alpha=5.0, resolution=101)
    ref = sampled_reference_posterior(MODEL, FAMILY, expert, agent=agent, alpha=5.0, initial=torch.tensor(beta),
                                      chains=32, warmup=150, draws=150, seed=1)
    assert ref.param_samples.shape == (32 * 150, 2) and ref.num_chains == 32
    d = ref.diagnostics
    assert d["sampler"] == "rwm" and d["solves"] > 32 * 150 // 2 and 0.1 < d["accept_prob"] < 0.5
    assert d["r_hat_max"] < 1.1 and d["ess_bulk_min"] > 200
    # the mean and spread of each parameter within a few Monte Carlo errors (ESS > 200) of the grid's
    g_mean = (grid.weights[:, None] * grid.param_samples).sum(0)
    g_sd = ((grid.weights[:, None] * (grid.param_samples - g_mean) ** 2).sum(0)).sqrt()
    s_sd = ref.param_samples.std(0)
    assert torch.allclose(ref.mean_params, g_mean, atol=float(4 * g_sd.max() / math.sqrt(d["ess_bulk_min"])) + 0.01)
    assert torch.allclose(s_sd, g_sd, rtol=0.15, atol=0.01)
    # every draw explains an optimal expert (the posterior is the prior restricted to such rewards)
    if agent == "optimal":
        from kdbirl.metrics.reference import expert_log_likelihood

        assert torch.isfinite(expert_log_likelihood(MODEL, FAMILY, expert, ref.param_samples[::50])).all()


def test_the_same_seed_gives_the_same_draws() -> None:
    expert = _expert([0.5, 1.0])
    a = sampled_reference_posterior(MODEL, FAMILY, expert, chains=4, warmup=10, draws=8, seed=3)
    b = sampled_reference_posterior(MODEL, FAMILY, expert, chains=4, warmup=10, draws=8, seed=3)
    c = sampled_reference_posterior(MODEL, FAMILY, expert, chains=4, warmup=10, draws=8, seed=4)
    assert torch.equal(a.param_samples, b.param_samples) and not torch.equal(a.param_samples, c.param_samples)


def test_bad_inputs_are_named() -> None:
    expert = _expert([0.5, 1.0])
    with pytest.raises(ValueError, match="^chains: got 1"):
        sampled_reference_posterior(MODEL, FAMILY, expert, chains=1)
    with pytest.raises(ValueError, match="^draws: got 3"):
        sampled_reference_posterior(MODEL, FAMILY, expert, draws=3)
    with pytest.raises(ValueError, match=r"^initial: got shape \(3,\)"):
        sampled_reference_posterior(MODEL, FAMILY, expert, initial=torch.zeros(3))
    with pytest.raises(ValueError, match="^initial: got a point that does not explain"):
        sampled_reference_posterior(MODEL, FAMILY, expert, initial=torch.tensor([-0.5, -1.0]))
    # an expert no prior draw explains (a box that holds none of its rewards) and no start: named
    boxed = LinearReward(MODEL, low=[-1.0, -1.0], high=[-0.5, -0.5])
    with pytest.raises(ValueError, match="^initial: got None, and none of 16 prior draws"):
        sampled_reference_posterior(MODEL, boxed, expert, chains=4)


def test_the_harness_samples_the_reference_beyond_three_parameters() -> None:
    cfg = parse_config({
        "name": "ref-rbf", "seeds": [0], "env": {"size": 5, "horizon": 10},
        "reward": {"family": "features", "features": {"kind": "rbf", "count": 4, "width": 0.3}, "true": "sample"},
        "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
        "methods": {"kdbirl": {"inference": "smc", "num_samples": 200, "calibration": "none"}},
        "metrics": {"reference": "exact", "reference_chains": 16, "reference_draws": 400}, "show_progress": False,
    })
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # 16 chains x 400 draws on this small grid mix: no warning
        run = harness.run_one(cfg, 0, show_progress=False)
    ref = run["reference"]
    assert ref["r_hat_max"] <= 1.1
    assert ref["sampler"] == "rwm" and ref["chains"] == 16 and ref["draws"] == 400
    assert len(ref["posterior_mean_params"]) == 4
    assert 0.0 <= ref["nevd"] < 1.0 and ref["solves"] > 0 and math.isfinite(ref["r_hat_max"])
    m = run["methods"]["kdbirl"]["metrics"]
    assert m["nevd_minus_exact"] == pytest.approx(m["nevd"] - ref["nevd"]) and m["w1_exact_params"] > 0.0
    with pytest.raises(Exception, match="reference_chains"):
        parse_config({**cfg.model_dump(mode="json"), "metrics": {"reference": "exact", "reference_chains": 1}})


def test_a_truth_outside_the_box_is_no_start_and_a_reference_without_one_is_named() -> None:
    data = {
        "name": "ref-out", "seeds": [0], "env": {"size": 5, "horizon": 10},
        "reward": {"family": "features", "features": {"kind": "rbf", "count": 4, "width": 0.3},
                   "true": [1.5, -0.5, 0.2, 0.0]},
        "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
        "methods": {"kdbirl": {"inference": "smc", "num_samples": 200, "calibration": "none"}},
        "metrics": {"reference": "exact", "reference_chains": 8, "reference_draws": 20}, "show_progress": False,
    }
    with pytest.raises(ValueError, match="^metrics.reference: got 'exact', but the truth lies outside the prior box"):
        harness.run_one(parse_config(data), 0, show_progress=False)


def test_a_reference_that_has_not_mixed_is_warned_of() -> None:
    cfg = parse_config({
        "name": "ref-short", "seeds": [0], "env": {"size": 5, "horizon": 10},
        "reward": {"family": "nonparametric", "target": [4, 4]},
        "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
        "methods": {"kdbirl": {"inference": "smc", "num_samples": 200, "calibration": "none"}},
        "metrics": {"reference": "exact", "reference_chains": 4, "reference_draws": 4}, "show_progress": False,
    })
    with pytest.warns(UserWarning, match=r"^metrics.reference: the sampled exact reference has R-hat .* raise "
                                         r"metrics.reference_draws \(now 4\)"):
        run = harness.run_one(cfg, 0, show_progress=False)
    assert not run["reference"]["r_hat_max"] <= 1.1
