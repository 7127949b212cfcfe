"""KD-BIRL's second round of training rewards in a truncated prior region (issue 27, item 3):
``KDBIRL(..., rounds=2)`` and :mod:`kdbirl.likelihood.truncation`."""
from __future__ import annotations

import math

import pytest
import torch

from kdbirl.demos import encode_pairs, expert_demonstrations, join_training_sets, training_set
from kdbirl.envs import gridworld_model
from kdbirl.likelihood import CKDELikelihood
from kdbirl.likelihood import tempering as tempering_module
from kdbirl.likelihood.truncation import (hpd_threshold, mean_neighbours, neighbour_bandwidth,
                                          truncated_prior_draws)
from kdbirl.pipeline import KDBIRL, second_round_seeds
from kdbirl.rewards import LinearReward

GRID, HORIZON, PAIRS = 4, 8, 30
TRUTH = torch.tensor([-1.0, 1.0], dtype=torch.float64)  # up and left: the paper's Figure 1 reward


@pytest.fixture(scope="module")
def problem():
    model = gridworld_model(GRID)
    family = LinearReward(model)
    expert = expert_demonstrations(model, family.rewards(TRUTH), PAIRS, horizon=HORIZON, seed=100)
    return model, family, expert


@pytest.fixture(scope="module")
def two_rounds(problem):
    """A grid posterior (deterministic given the likelihood) after two rounds, and its KDBIRL."""
    model, family, expert = problem
    kd = KDBIRL(model, family, horizon=HORIZON, inference="grid", grid_resolution=41, rounds=2,
                second_round_rewards=60)
    return kd, kd.fit(expert, seed=0, show_progress=False)


def angle(theta: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.atan2(theta[..., 1], theta[..., 0]))


def test_second_round_rewards_lie_in_the_region_and_number_k2(two_rounds):
    kd, post = two_rounds
    K1 = kd.training_rewards
    lik1, train1 = kd.first_round
    union = kd.training_data
    assert train1.reward_params.shape[0] == K1 and union.reward_params.shape[0] == K1 + 60
    assert torch.equal(union.reward_params[:K1], train1.reward_params)
    second = union.reward_params[K1:]
    assert post.diagnostics["second_round_rewards"] == 60 and post.diagnostics["rounds"] == 2
    # the region: log prior + tau_1 log L_1 above the threshold (lik1 still holds the expert set)
    tau1, t = post.diagnostics["first_round_tau"], post.diagnostics["truncation_threshold"]
    log_density = tau1 * lik1(None, second) + kd.reward_prior().log_prob(second)
    assert bool((log_density >= t).all())
    # ... which holds the first posterior's stated mass and excludes part of the prior
    assert 0.0 < post.diagnostics["truncation_prior_share"] < 1.0
    box = kd.family.sample_prior(4000, generator=torch.Generator().manual_seed(5))
    outside = tau1 * lik1(None, box) + kd.reward_prior().log_prob(box) < t
    assert 0.05 < float(outside.double().mean()) < 0.99
    # each second-round agent has the first round's pairs per reward, in its own trajectories
    assert post.diagnostics["second_round_pairs"] == math.ceil(len(train1) * 60 / K1)
    per = torch.bincount(union.reward_index, minlength=K1 + 60)
    assert int(per[K1:].sum()) == post.diagnostics["second_round_pairs"]
    assert int(union.pairs.trajectory_ids[len(train1):].min()) > int(train1.pairs.trajectory_ids.max())


def test_union_likelihood_equals_a_ckde_fitted_on_the_union_pairs(two_rounds, problem):
    kd, post = two_rounds
    model, family, expert = problem
    union, lik = kd.training_data, kd.likelihood
    assert lik.reward_bandwidth == post.diagnostics["reward_bandwidth"] < 0.03  # the neighbour rule narrowed h'
    direct = CKDELikelihood(encode_pairs(model, union.pairs.states, union.pairs.actions),
                            union.pair_reward_params, state_bandwidth=0.03,
                            reward_bandwidth=lik.reward_bandwidth, reward_metric="cosine")
    inputs = encode_pairs(model, expert.states, expert.actions)
    assert kd.repeats == "once"  # the optimal agent's default: each trajectory's distinct pairs once
    keyed = torch.cat([expert.trajectory_ids[:, None].to(inputs.dtype), inputs], 1)
    direct.set_expert(torch.unique(keyed, dim=0)[:, 1:])
    theta = family.sample_prior(257, generator=torch.Generator().manual_seed(3))
    theta = torch.cat([theta, union.reward_params[::7]])  # the training rewards themselves too
    torch.testing.assert_close(lik(None, theta), direct(None, theta), rtol=0.0, atol=1e-12)


def test_two_rounds_are_reproducible_and_seeded(problem):
    model, family, expert = problem

    def run(seed: int):
        kd = KDBIRL(model, family, horizon=HORIZON, rounds=2, num_samples=200, second_round_rewards=40)
        return kd, kd.fit(expert, seed=seed, show_progress=False)

    (kd_a, a), (kd_b, b), (kd_c, c) = run(0), run(0), run(1)
    assert torch.equal(a.param_samples, b.param_samples)
    assert torch.equal(kd_a.training_data.reward_params, kd_b.training_data.reward_params)
    assert not torch.equal(kd_a.training_data.reward_params[-40:], kd_c.training_data.reward_params[-40:])
    # a second fit on the same object starts again from the first round's CKDE, not the union
    again = kd_a.fit(expert, seed=0, show_progress=False)
    assert torch.equal(again.param_samples, a.param_samples)
    assert kd_a.training_data.reward_params.shape[0] == kd_a.training_rewards + 40
    assert len(set(second_round_seeds(0)) | set(second_round_seeds(1))) == 4


def test_rounds_one_is_unchanged(problem):
    """``rounds: 1`` with the second round's settings set is the default path, bit for bit."""
    model, family, expert = problem
    default = KDBIRL(model, family, horizon=HORIZON, num_samples=200).fit(expert, seed=2, show_progress=False)
    kd = KDBIRL(model, family, horizon=HORIZON, num_samples=200, rounds=1, truncation_mass=0.5,
                second_round_rewards=3, second_round_bandwidth=0.5)
    one = kd.fit(expert, seed=2, show_progress=False)
    assert torch.equal(default.param_samples, one.param_samples)
    assert default.diagnostics == one.diagnostics
    assert kd.first_round is None and kd.likelihood.num_training_rewards == kd.training_rewards


def test_two_rounds_posterior_near_the_truth(two_rounds, problem):
    """Figure 1's up-left reward: the two-round grid posterior's mean points within 10 degrees of
    the truth (135 degrees) and its central 90 % interval of the direction holds it."""
    kd, post = two_rounds
    probs, theta = post.weights, post.param_samples
    mean_angle = float(angle((probs[:, None] * theta).sum(0)))
    assert abs(mean_angle - 135.0) < 10.0
    a = angle(theta)
    order = torch.argsort(a)
    cdf = torch.cumsum(probs[order], 0)
    lo = float(a[order][int(torch.searchsorted(cdf, torch.tensor(0.05, dtype=cdf.dtype)))])
    hi = float(a[order][int(torch.searchsorted(cdf, torch.tensor(0.95, dtype=cdf.dtype)))])
    assert lo <= 135.0 <= hi
    assert post.timings["first_round"] > 0 and post.timings["data"] > 0


def test_recalibration_takes_truths_only_from_the_first_round(problem, monkeypatch):
    """The second round's agents are not prior draws: the union's calibration may use the first
    ``K`` agents as simulated experts, never the second round's."""
    model, family, expert = problem
    counts = []
    real = tempering_module.training_simulations

    def spy(likelihood, training, count, n):
        counts.append((count, training.reward_params.shape[0]))
        return real(likelihood, training, count, n)

    monkeypatch.setattr(tempering_module, "training_simulations", spy)
    kd = KDBIRL(model, family, horizon=HORIZON, num_samples=100, rounds=2, calibration_sims=300)
    kd.fit(expert, seed=0, show_progress=False)
    K = kd.training_rewards
    assert counts == [(K, K), (K, 2 * K)]  # J = 300 > 2K: the union's would have used all 2K


def test_training_set_with_given_rewards_and_the_join(problem):
    model, family, _ = problem
    params = family.sample_prior(7, generator=torch.Generator().manual_seed(1))
    ts = training_set(model, family, 7, 70, horizon=HORIZON, seed=4, reward_params=params, show_progress=False)
    assert torch.equal(ts.reward_params, params) and len(ts) == 70
    assert torch.equal(ts.rewards, family.rewards(params))
    again = training_set(model, family, 7, 70, horizon=HORIZON, seed=4, reward_params=params, show_progress=False)
    assert torch.equal(again.pairs.states, ts.pairs.states)
    for bad in (params[:3], params[:, :1], params.long(), torch.full((7, 2), math.nan, dtype=torch.float64)):
        with pytest.raises(ValueError, match="^reward_params: "):
            training_set(model, family, 7, 70, horizon=HORIZON, reward_params=bad, show_progress=False)
    other = training_set(model, family, 3, 30, horizon=HORIZON, seed=5, show_progress=False)
    joined = join_training_sets([ts, other])
    assert joined.reward_params.shape == (10, 2) and len(joined) == 100
    assert torch.equal(joined.reward_index, torch.cat([ts.reward_index, other.reward_index + 7]))
    assert torch.equal(joined.pair_reward_params[70:], other.pair_reward_params)
    with pytest.raises(ValueError, match="^parts: "):
        join_training_sets([])
    with pytest.raises(ValueError, match="^parts: "):
        join_training_sets([ts, training_set(gridworld_model(3), LinearReward(gridworld_model(3)), 2, 10,
                                             horizon=4, show_progress=False)])


def test_hpd_threshold():
    ld = torch.tensor([0.0, -1.0, -2.0, -3.0, -math.inf], dtype=torch.float64)
    w = torch.tensor([0.4, 0.3, 0.2, 0.1, 0.5], dtype=torch.float64)  # the -inf point's weight does not count
    assert hpd_threshold(ld, w, 0.4) == 0.0
    assert hpd_threshold(ld, w, 0.7) == -1.0
    assert hpd_threshold(ld, w, 0.71) == -2.0
    assert hpd_threshold(ld, w, 0.95) == -3.0
    assert hpd_threshold(ld, None, 0.5) == -1.0  # equal weights over the four finite points
    assert hpd_threshold(torch.tensor([-math.inf, 1.0]), torch.tensor([0.9, 0.1]), 0.5) == 1.0
    for bad in (0.0, 1.0, math.nan, "x"):
        with pytest.raises(ValueError, match="^truncation_mass: "):
            hpd_threshold(ld, w, bad)
    with pytest.raises(ValueError, match="^weights: "):
        hpd_threshold(ld, w[:3], 0.5)


def test_truncated_prior_draws_and_a_region_too_small():
    gen = torch.Generator().manual_seed(0)

    def propose(b):
        return torch.rand(b, 2, dtype=torch.float64, generator=gen)

    def log_density(t):
        return -t[:, 0]

    draws, share = truncated_prior_draws(log_density, propose, 50, -0.25, batch=64)
    assert draws.shape == (50, 2) and bool((draws[:, 0] <= 0.25).all())
    assert 0.1 < share < 0.45  # the region's prior mass is 0.25
    with pytest.raises(ValueError, match="^truncation_mass: "):
        truncated_prior_draws(log_density, propose, 10, -1e-6, batch=64, max_proposals=640)


def test_neighbour_bandwidth_keeps_the_first_rounds_neighbour_count():
    family = LinearReward(gridworld_model(4))
    first = family.sample_prior(100, generator=torch.Generator().manual_seed(0))
    a = torch.deg2rad(torch.linspace(100.0, 120.0, 80, dtype=torch.float64))
    second = torch.stack([a.cos(), a.sin()], 1) * 0.7  # a 20-degree wedge: far denser than the prior
    h = neighbour_bandwidth(first, second, 0.03, "cosine")
    assert h < 0.03
    target = mean_neighbours(first, first, 0.03, "cosine", same=True)
    union = torch.cat([second, first])
    assert mean_neighbours(second, union, h, "cosine", same=True) == pytest.approx(target, rel=1e-6)
    # a second round no denser than the first (its rewards spread, the first's in a 5-degree wedge): h' stays
    b = torch.deg2rad(torch.linspace(0.0, 5.0, 100, dtype=torch.float64))
    wedge = torch.stack([b.cos(), b.sin()], 1)
    spread = family.sample_prior(20, generator=torch.Generator().manual_seed(1))
    assert neighbour_bandwidth(wedge, spread, 0.03, "cosine") == 0.03


def test_rounds_validation(problem):
    model, family, _ = problem
    for key, value in (("rounds", 3), ("rounds", 0), ("truncation_mass", 1.0), ("truncation_mass", 0.0),
                       ("second_round_rewards", 0), ("second_round_bandwidth", "wide"),
                       ("second_round_bandwidth", -0.1)):
        with pytest.raises(ValueError, match=key):
            KDBIRL(model, family, horizon=HORIZON, **{key: value})
    from kdbirl.envs.mountaincar import MountainCar
    from kdbirl.rewards import make_reward_family

    car = MountainCar({"bins": [5, 5], "bias": True, "quadrature": 2})
    with pytest.raises(ValueError, match="^rounds: got 2, expected 1 on a control task"):
        KDBIRL(car.model(), make_reward_family("features", car.model()), horizon=car.horizon, simulator=car.task,
               calibration="none", rounds=2)


def test_region_calibration_draws_truths_and_design_inside_the_region(problem):
    """``calibrate_tempering(region=...)``: every reward the calibration scores (design points and
    truths) lies in the region, and the result differs from the whole prior's."""
    model, family, _ = problem
    ts = training_set(model, family, 40, 400, horizon=HORIZON, seed=0, show_progress=False)
    lik = CKDELikelihood.from_training_set(ts, reward_bandwidth=0.03)
    seen = []
    set_sums = lik.set_log_likelihoods  # the calibration scores every reward through the folded set sums

    def recording(theta, weights):
        seen.append(theta.detach().clone())
        return set_sums(theta, weights)

    lik.set_log_likelihoods = recording

    def region(theta):
        return theta[:, 1] > 0.5

    common = dict(expert_pairs=20, horizon=HORIZON, simulations=40, design_points=256, seed=3)
    inside = tempering_module.calibrate_tempering(lik, model, family, region=region, training=ts, **common)
    scored = torch.cat(seen)
    assert scored.shape[0] == 256 + 40 and bool((scored[:, 1] > 0.5).all())
    seen.clear()
    whole = tempering_module.calibrate_tempering(lik, model, family, training=ts, **common)
    assert bool((torch.cat(seen)[:, 1] <= 0.5).any())
    assert (inside.tau, inside.coverage_error) != (whole.tau, whole.coverage_error)
    with pytest.raises(ValueError, match="^region: "):
        tempering_module.calibrate_tempering(lik, model, family, region=lambda t: t[:, 0] > 2.0, **common)


def test_region_calibration_keeps_the_posterior_in_the_region(problem):
    model, family, expert = problem
    kd = KDBIRL(model, family, horizon=HORIZON, num_samples=300, rounds=2, second_round_calibration="region")
    post = kd.fit(expert, seed=0, show_progress=False)
    lik1, _ = kd.first_round
    tau1, t = post.diagnostics["first_round_tau"], post.diagnostics["truncation_threshold"]
    theta = post.param_samples
    assert bool((tau1 * lik1(None, theta) + kd.reward_prior().log_prob(theta) >= t).all())
    assert abs(float(angle(theta.mean(0))) - 135.0) < 15.0
    # the same settings with the whole prior's calibration: another power
    kd_prior = KDBIRL(model, family, horizon=HORIZON, num_samples=300, rounds=2)
    assert kd_prior.fit(expert, seed=0, show_progress=False).diagnostics["tau"] != post.diagnostics["tau"]
