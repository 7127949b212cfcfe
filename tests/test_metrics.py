"""Metrics on hand-made cases with known answers.

Most cases use the deterministic 2x2 Gridworld with gamma = 0.5, states
``s = x * 2 + y``: 0 = (0, 0), 1 = (0, 1), 2 = (1, 0), 3 = (1, 1), and the
goal reward ``R* = e_3``. By hand: ``V* = (0.5, 1, 1, 2)``, so with a uniform
start ``J* = 1.125``. The uniform-random policy has a symmetric transition
matrix, so the uniform start is stationary and ``J_unif = mean(R*) / (1 -
gamma) = 0.5``. The wrong reward ``e_0`` sends the agent to state 0: under
``R*`` only state 3 collects its 1 (once, before leaving), so ``J_hat = 0.25``
and ``EVD = 0.875``.
"""
import math

import pytest
import torch

from kdbirl.envs import gridworld_model
from kdbirl.metrics import (
    action_loss, canonicalize, cosine_similarity, coverage, epic_distance, evd, normalized_evd, pearson,
    posterior_coverage, posterior_evd, sbc_histogram, sbc_ranks, summarize, truth_returns,
    wasserstein1,
)
from kdbirl.posterior import Posterior

F64 = torch.float64


def e(i: int, n: int = 4) -> torch.Tensor:
    r = torch.zeros(n, dtype=F64)
    r[i] = 1.0
    return r


@pytest.fixture
def grid():
    return gridworld_model(2, gamma=0.5)


# --------------------------------------------------------------------------- EVD


def test_evd_of_true_and_affinely_rescaled_reward_is_zero(grid):
    assert evd(grid, e(3), e(3)) == 0.0
    assert evd(grid, e(3), 3.0 * e(3) - 7.0) == pytest.approx(0.0, abs=1e-12)


def test_evd_of_wrong_goal_matches_hand_computation(grid):
    assert evd(grid, e(3), e(0)) == pytest.approx(0.875, abs=1e-10)


def test_evd_uses_start_distribution(grid):
    start_at_origin = gridworld_model(2, gamma=0.5, start_distribution=[1.0, 0, 0, 0])
    # V*(0) = 0.5, V^{pi_hat}(0) = 0: the agent never leaves state 0.
    assert evd(start_at_origin, e(3), e(0)) == pytest.approx(0.5, abs=1e-10)


def test_evd_batch_returns_one_value_per_estimate(grid):
    out = evd(grid, e(3), torch.stack([e(3), e(0)]))
    assert out.shape == (2,)
    torch.testing.assert_close(out, torch.tensor([0.0, 0.875], dtype=F64), atol=1e-10, rtol=0)


def test_evd_of_constant_estimate_is_gap_to_uniform_random_policy(grid):
    # All actions tie, so pi_hat is uniform: EVD = J* - J_unif = 1.125 - 0.5.
    assert evd(grid, e(3), torch.ones(4, dtype=F64)) == pytest.approx(0.625, abs=1e-10)


def test_evd_rejects_batched_true_reward(grid):
    with pytest.raises(ValueError, match="true_reward"):
        evd(grid, torch.stack([e(3), e(0)]), e(3))


def test_posterior_evd_is_weighted_average_of_per_sample_evd(grid):
    samples = torch.stack([e(3), e(0)])
    assert posterior_evd(grid, e(3), samples) == pytest.approx(0.4375, abs=1e-10)
    weights = torch.tensor([0.25, 0.75], dtype=F64)
    assert posterior_evd(grid, e(3), samples, weights) == pytest.approx(0.75 * 0.875, abs=1e-10)


def test_posterior_evd_subsamples_deterministically_keeping_the_mass(grid):
    samples = torch.cat([e(3).expand(50, 4), e(0).expand(50, 4)])
    first = posterior_evd(grid, e(3), samples, max_samples=10)
    assert first == pytest.approx(0.4375, abs=1e-10)
    assert posterior_evd(grid, e(3), samples, max_samples=10) == first
    # a grid posterior with most of its points at zero weight keeps its mass
    weights = torch.zeros(100, dtype=F64)
    weights[[0, 99]] = torch.tensor([0.2, 0.8], dtype=F64)
    assert posterior_evd(grid, e(3), samples, weights, max_samples=10) == pytest.approx(0.8 * 0.875, abs=1e-10)


def test_normalized_evd_values(grid):
    assert normalized_evd(grid, e(3), e(3)) == 0.0
    assert normalized_evd(grid, e(3), torch.ones(4, dtype=F64)) == pytest.approx(1.0, abs=1e-10)
    # worse than acting at random: 0.875 / (1.125 - 0.5)
    assert normalized_evd(grid, e(3), e(0)) == pytest.approx(1.4, abs=1e-10)


def test_normalized_evd_is_zero_when_no_policy_beats_random(grid):
    assert normalized_evd(grid, torch.full((4,), 2.0, dtype=F64), e(0)) == 0.0


def test_normalized_evd_of_random_rewards_is_non_negative_and_finite():
    model = gridworld_model(3, slip=0.1, gamma=0.9)
    g = torch.Generator().manual_seed(0)
    out = normalized_evd(model, torch.rand(9, generator=g, dtype=F64), torch.rand(16, 9, generator=g, dtype=F64))
    assert out.shape == (16,) and bool((out >= 0).all()) and bool(torch.isfinite(out).all())


# --------------------------------------------------------------------------- action loss


def test_truth_returns_match_hand_computation(grid):
    optimal, uniform = truth_returns(grid, e(3))
    assert optimal == pytest.approx(1.125, abs=1e-10)
    assert uniform == pytest.approx(0.5, abs=1e-10)


def test_truth_returns_on_a_slip_grid_equal_dense_solves_and_leave_metrics_unchanged():
    from kdbirl.mdp.planning import greedy_policy, q_from_values, uniform_policy, value_iteration

    model = gridworld_model(3, gamma=0.9, slip=0.2)
    r = torch.linspace(-1.0, 1.0, 9, dtype=F64)
    fresh = gridworld_model(3, gamma=0.9, slip=0.2)  # no cached references
    estimate = torch.roll(r, 1)
    before = normalized_evd(fresh, r, estimate)
    optimal, uniform = truth_returns(model, r)
    P = model.transitions  # [S, A, S]
    def dense_return(pi):
        P_pi = torch.einsum("sa,sat->st", pi, P)
        V = torch.linalg.solve(torch.eye(9, dtype=F64) - 0.9 * P_pi, r)
        return float(model.start_distribution @ V)
    V = value_iteration(model, r).values.reshape(1, -1)
    pi_star = greedy_policy(q_from_values(model, r[None], V))[0]
    assert optimal == pytest.approx(dense_return(pi_star), abs=1e-9)
    assert uniform == pytest.approx(dense_return(uniform_policy(model)), abs=1e-9)
    assert normalized_evd(model, r, estimate) == pytest.approx(before, abs=1e-10)
    with pytest.raises(ValueError, match="tie_tol"):
        truth_returns(model, r, tie_tol=-1.0)


def test_action_loss_zero_for_truth(grid):
    assert action_loss(grid, e(3), e(3)) == 0.0
    assert action_loss(grid, e(3), 2.0 * e(3) + 1.0) == 0.0


def test_action_loss_one_when_greedy_action_never_optimal(grid):
    # Goal at state 0: stay at 0, down from 1, left from 2, left (first of left/down) from 3;
    # R* wants up/right, right, up, and stay/up/right respectively.
    assert action_loss(grid, e(3), e(0)) == 1.0


def test_action_loss_counts_suboptimal_states(grid):
    # Goal at state 1: up from 0 (optimal), stay at 1 (wrong), up from 2 (first of the
    # up/left tie: optimal), left from 3 (wrong).
    assert action_loss(grid, e(3), e(1)) == 0.5
    torch.testing.assert_close(
        action_loss(grid, e(3), torch.stack([e(3), e(1), e(0)])), torch.tensor([0.0, 0.5, 1.0], dtype=F64)
    )


# --------------------------------------------------------------------------- reward distances


def test_pearson_values():
    a = torch.tensor([1.0, 2.0, 3.0, 5.0], dtype=F64)
    assert pearson(a, 2 * a + 1) == pytest.approx(1.0)
    assert pearson(a, -a) == pytest.approx(-1.0)
    assert pearson(torch.tensor([1.0, 0.0, -1.0]), torch.tensor([0.0, 1.0, 0.0])) == pytest.approx(0.0, abs=1e-15)
    assert pearson(a, torch.full((4,), 3.0, dtype=F64)) == 0.0


def test_pearson_shape_mismatch_raises():
    with pytest.raises(ValueError, match="b"):
        pearson(torch.ones(3), torch.ones(4))


def test_canonical_form_of_state_reward(grid):
    r = torch.tensor([1.0, 2.0, 4.0, -3.0], dtype=F64)
    C = canonicalize(grid, r)
    expected = 0.5 * (r - r.mean())  # gamma (R(s') - mean R), whatever s and a
    torch.testing.assert_close(C, expected[None, None, :].expand(4, 5, 4))


def test_epic_identical_negated_scaled(grid):
    r = torch.tensor([1.0, 2.0, 4.0, -3.0], dtype=F64)
    assert epic_distance(grid, r, r) == pytest.approx(0.0, abs=1e-7)
    assert epic_distance(grid, r, -r) == pytest.approx(1.0, abs=1e-12)
    assert epic_distance(grid, r, 5.0 * r) == pytest.approx(0.0, abs=1e-7)


def test_epic_of_state_rewards_is_pearson_distance(grid):
    a = torch.tensor([1.0, 2.0, 4.0, -3.0], dtype=F64)
    b = torch.tensor([0.0, 1.0, 1.0, 2.0], dtype=F64)
    assert epic_distance(grid, a, b) == pytest.approx(math.sqrt((1 - pearson(a, b)) / 2), abs=1e-12)


@pytest.mark.parametrize("weighting", ["uniform", "transitions"])
def test_epic_invariant_to_potential_shaping_and_scaling(weighting):
    model = gridworld_model(3, slip=0.2, gamma=0.9)
    g = torch.Generator().manual_seed(3)
    r, other, phi = (torch.randn(9, generator=g, dtype=F64) for _ in range(3))
    shaped = r[:, None, None] + model.gamma * phi[None, None, :] - phi[:, None, None]
    shaped = 3.0 * shaped.expand(9, 5, 9).clone()
    assert epic_distance(model, r, shaped, weighting=weighting) == pytest.approx(0.0, abs=1e-7)
    assert epic_distance(model, shaped, other, weighting=weighting) == pytest.approx(
        epic_distance(model, r, other, weighting=weighting), abs=1e-12
    )


def test_epic_of_pure_shaping_against_constant_is_zero(grid):
    phi = torch.tensor([0.3, -1.0, 2.0, 0.5], dtype=F64)
    shaping = (grid.gamma * phi[None, None, :] - phi[:, None, None]).expand(4, 5, 4)
    assert epic_distance(grid, shaping, torch.full((4,), 2.0, dtype=F64)) == 0.0
    assert epic_distance(grid, shaping, e(3)) == pytest.approx(math.sqrt(0.5))


def test_epic_bad_weighting_raises(grid):
    with pytest.raises(ValueError, match="weighting"):
        epic_distance(grid, e(3), e(0), weighting="sampled")


def test_cosine_similarity():
    a = torch.tensor([1.0, 0.0], dtype=F64)
    assert cosine_similarity(a, torch.tensor([3.0, 0.0])) == pytest.approx(1.0)
    assert cosine_similarity(a, torch.tensor([1.0, 1.0])) == pytest.approx(1 / math.sqrt(2))
    assert cosine_similarity(a, torch.tensor([-2.0, 0.0])) == pytest.approx(-1.0)
    assert cosine_similarity(a, torch.zeros(2)) == 0.0


# --------------------------------------------------------------------------- calibration


def test_coverage_counts_inclusive_intervals():
    r = torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=F64)
    lo = torch.tensor([-1.0, 1.0, 2.5, 0.0], dtype=F64)
    hi = torch.tensor([1.0, 2.0, 3.0, 2.0], dtype=F64)
    assert coverage(r, lo, hi) == 0.5


def test_posterior_coverage_uses_credible_interval():
    samples = torch.linspace(0.0, 1.0, 101, dtype=F64)[:, None].expand(101, 3).clone()
    post = Posterior("test", samples)
    lo, hi = post.credible_interval(0.9)
    truth = torch.tensor([0.5, 0.01, 0.99], dtype=F64)  # inside, below, above the central 90%
    assert float(lo[0]) > 0.01 and float(hi[0]) < 0.99
    assert posterior_coverage(post, truth, 0.9) == pytest.approx(1 / 3)


def _naive_unit_coverage(samples, weights, truth, level):
    """Coverage of the unit-norm rewards, by a loop over states: each sample over its norm, the
    weighted quantile the smallest value whose cumulative weight reaches the level."""
    keep = [i for i in range(samples.shape[0]) if float(samples[i].norm()) > 0 and float(weights[i]) > 0]
    unit = torch.stack([samples[i] / samples[i].norm() for i in keep])
    w = torch.stack([weights[i] for i in keep])
    w = w / w.sum()
    t = truth / truth.norm()
    inside = 0
    for s in range(samples.shape[1]):
        order = torch.argsort(unit[:, s])
        cw = torch.cumsum(w[order], 0)
        lo = unit[order[int((cw < (1 - level) / 2).sum())], s]
        hi = unit[order[min(int((cw < (1 + level) / 2).sum()), len(keep) - 1)], s]
        inside += int(lo <= t[s] <= hi)
    return inside / samples.shape[1]


def test_posterior_coverage_up_to_scale_ignores_each_samples_scale():
    g = torch.Generator().manual_seed(0)
    direction = torch.tensor([1.0, -2.0, 0.5, 0.0, 3.0, -1.5], dtype=F64)
    samples = direction + 0.4 * torch.randn(400, 6, generator=g, dtype=F64)
    scales = 0.05 + 0.95 * torch.rand(400, generator=g, dtype=F64)  # each sample's scale below the truth's
    plain, scaled = Posterior("plain", samples), Posterior("scaled", samples * scales[:, None])
    truth = 1.2 * direction
    unit = posterior_coverage(scaled, truth, 0.9, up_to_scale=True)
    assert unit == posterior_coverage(plain, truth, 0.9, up_to_scale=True)  # invariant to every sample's scale
    assert unit == pytest.approx(_naive_unit_coverage(samples, torch.ones(400, dtype=F64), truth, 0.9))
    assert unit == 1.0 and posterior_coverage(scaled, truth, 0.9) == pytest.approx(2 / 6)  # the two small states


def test_posterior_coverage_up_to_scale_weights_and_zero_rewards():
    g = torch.Generator().manual_seed(1)
    samples = torch.randn(60, 5, generator=g, dtype=F64)
    samples[[3, 17]] = 0.0  # no direction: dropped, the others' weights renormalised
    weights = torch.rand(60, generator=g, dtype=F64)
    weights[[5, 8, 40]] = 0.0
    weights = weights / weights.sum()
    truth = torch.tensor([0.3, -0.2, 0.1, 0.4, -0.5], dtype=F64)
    post = Posterior("w", samples, weights=weights)
    for level in (0.5, 0.9):
        assert posterior_coverage(post, truth, level, up_to_scale=True) == pytest.approx(
            _naive_unit_coverage(samples, weights, truth, level))
    lo, hi = post.credible_interval(0.9, up_to_scale=True)
    assert bool((lo >= -1).all() and (hi <= 1).all() and (lo <= hi).all())
    tiny = Posterior("tiny", samples * 1e-200, weights=weights)  # a tiny reward keeps its direction
    assert posterior_coverage(tiny, truth * 1e-200, 0.9, up_to_scale=True) == posterior_coverage(
        post, truth, 0.9, up_to_scale=True)
    assert posterior_coverage(post, torch.zeros(5, dtype=F64), 0.9, up_to_scale=True) is None  # no direction
    with pytest.raises(ValueError, match="up_to_scale: every sample's reward is zero"):
        Posterior("zero", torch.zeros(4, 5, dtype=F64)).credible_interval(0.9, up_to_scale=True)
    with pytest.raises(ValueError, match="up_to_scale: got 'yes', expected True or False"):
        post.credible_interval(0.9, up_to_scale="yes")


def test_summarize_adds_coverage_up_to_scale_when_asked(grid):
    post = Posterior("test", 0.5 * e(3).expand(10, 4).clone() + 0.01 * torch.arange(10.0)[:, None])
    out = summarize(grid, e(3), post, up_to_scale=True)
    assert out["coverage_90_up_to_scale"] == posterior_coverage(post, e(3), 0.9, up_to_scale=True)
    assert "coverage_90_up_to_scale" not in summarize(grid, e(3), post)


def test_sbc_ranks_count_samples_below_truth():
    assert int(sbc_ranks(torch.tensor(0.5), torch.tensor([0.1, 0.7, 0.3]))) == 2
    samples = torch.tensor([[0.0, 5.0], [1.0, 6.0], [2.0, 7.0]], dtype=F64)  # [L=3, d=2]
    assert sbc_ranks(torch.tensor([1.5, 4.0]), samples).tolist() == [2, 0]


def test_sbc_histogram_bins_ranks():
    ranks = torch.tensor([0, 1, 1, 3, 3, 3])
    assert sbc_histogram(ranks, num_samples=3).tolist() == [1, 2, 0, 3]
    assert sbc_histogram(ranks, num_samples=3, bins=2).tolist() == [3, 3]
    with pytest.raises(ValueError, match="ranks"):
        sbc_histogram(torch.tensor([4]), num_samples=3)


def test_wasserstein1_point_masses_and_shift():
    assert wasserstein1(torch.tensor([0.0]), torch.tensor([3.0])) == pytest.approx(3.0)
    x = torch.randn(200, generator=torch.Generator().manual_seed(0), dtype=F64)
    assert wasserstein1(x, x + 2.0) == pytest.approx(2.0, abs=1e-12)
    assert wasserstein1(x, x) == 0.0


def test_wasserstein1_weighted():
    a = torch.tensor([0.0, 1.0], dtype=F64)
    assert wasserstein1(a, torch.tensor([0.0]), weights_a=torch.tensor([3.0, 1.0])) == pytest.approx(0.25)
    b = torch.tensor([0.0, 2.0], dtype=F64)
    # integral of |F_a - F_b|: on [0, 1) |0.5 - 0.25| = 0.25, on [1, 2) |1.0 - 0.25| = 0.75
    w1 = wasserstein1(torch.tensor([0.0, 1.0]), b, torch.tensor([0.5, 0.5]), torch.tensor([0.25, 0.75]))
    assert w1 == pytest.approx(1.0)


def test_wasserstein1_multivariate_is_mean_of_marginals():
    assert wasserstein1(torch.zeros(1, 2), torch.tensor([[1.0, 3.0]])) == pytest.approx(2.0)


def test_wasserstein1_dimension_mismatch_raises():
    with pytest.raises(ValueError, match="samples_b"):
        wasserstein1(torch.zeros(3, 2), torch.zeros(3, 3))


def test_summarize_returns_standard_keys(grid):
    truth = e(3)
    g = torch.Generator().manual_seed(0)
    samples = truth + 0.05 * torch.randn(40, 4, generator=g, dtype=F64)
    params = torch.tensor([1.0, 1.0], dtype=F64) + 0.1 * torch.randn(40, 2, generator=g, dtype=F64)
    post = Posterior("test", samples, param_samples=params)
    reference = Posterior("reference", samples[:20] + 1.0, weights=torch.full((20,), 0.05, dtype=F64))
    out = summarize(grid, truth, post, true_params=torch.tensor([1.0, 1.0]), reference=reference)
    assert set(out) == {
        "evd", "evd_posterior", "nevd", "action_loss", "pearson", "epic", "coverage_90", "cosine", "w1_reference",
    }
    assert all(isinstance(v, float) and math.isfinite(v) for v in out.values())
    assert out["evd"] == pytest.approx(0.0, abs=1e-12) and out["action_loss"] == 0.0
    assert out["pearson"] > 0.99 and out["epic"] < 0.1 and out["cosine"] > 0.99
    assert out["w1_reference"] == pytest.approx(1.0, abs=0.2)


def test_summarize_omits_optional_keys_and_names_coverage_by_level(grid):
    post = Posterior("test", e(3).expand(10, 4).clone())
    out = summarize(grid, e(3), post, true_params=torch.ones(2), level=0.5)
    assert set(out) == {"evd", "evd_posterior", "nevd", "action_loss", "pearson", "epic", "coverage_50"}
    assert out["coverage_50"] == 1.0 and out["evd_posterior"] == 0.0
