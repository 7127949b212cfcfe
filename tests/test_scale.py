"""KD-BIRL past the paper's sizes: no mass where the cosine is undefined, the sizing rule."""
import math

import pytest
import torch

from kdbirl import metrics
from kdbirl.demos import expert_demonstrations
from kdbirl.envs import gridworld_model
from kdbirl.pipeline import KDBIRL, training_set_size
from kdbirl.posterior import Posterior
from kdbirl.rewards import FeatureSpec, LinearReward, NonparametricReward, make_reward_family


def test_grid_posterior_at_l32_does_not_collapse_onto_the_zero_reward():
    # the case: l = 32, beta = [0.5, 1], n = 30, K = 100, m = 1000, exact grid; before the
    # fix the grid put all its mass on beta = 0 (mean ~4e-13, nEVD 1.0); the plain CKDE posterior, as there
    model = gridworld_model(32)
    family = LinearReward(model)
    beta = torch.tensor([0.5, 1.0], dtype=torch.float64)
    reward = family.rewards(beta)
    nevds = []
    for seed in range(3):
        expert = expert_demonstrations(model, reward, 30, horizon=64, seed=seed)
        post = KDBIRL(model, family, training_rewards=100, training_pairs=1000, horizon=64,
                      inference="grid", calibration="none").fit(expert, seed=seed, show_progress=False)
        zero = post.param_samples.norm(dim=-1) <= 1e-12  # the grid point at the origin
        assert zero.sum() == 1 and post.weights[zero].item() == 0.0
        mean = post.mean_params
        assert mean.norm() > 0.1
        assert metrics.cosine_similarity(mean, beta) > 0.5
        nevds.append(metrics.normalized_evd(model, reward, family.rewards(mean)))
    # the collapsed posterior planned to nEVD 1.0 in every seed; with the paper's K and m at
    # S = 1024 the plain CKDE is coarse (the sizing rule is what keeps accuracy), but no seed
    # comes near the collapse and at least one plans optimally
    assert max(nevds) < 0.5
    assert min(nevds) == pytest.approx(0.0, abs=1e-9)


def test_prior_draws_and_sampler_starts_avoid_the_undefined_cosine():
    family = make_reward_family("linear", gridworld_model(4), low=[0.0, 0.0], high=[1.0, 1.0])
    assert not family.distance_defined(torch.zeros(1, 2))[0]
    assert family.distance_defined(torch.tensor([[1e-6, 0.0]]))[0]
    assert NonparametricReward(4).distance_defined(torch.zeros(1, 4))[0]  # Euclidean: defined everywhere
    with pytest.raises(ValueError, match="init_strategy: got 'median'"):
        KDBIRL(gridworld_model(4), LinearReward(gridworld_model(4)), inference="nuts", init_strategy="median")
    degenerate = make_reward_family("linear", gridworld_model(4), low=[-1.0, 0.0], high=[1.0, 1e-13])
    draws = degenerate.sample_prior(2000, torch.Generator().manual_seed(0))
    assert degenerate.distance_defined(draws).all()


def test_sizing_rule_gives_paper_values_at_paper_sizes_and_grows_with_states():
    sizes = {}
    for l in (4, 8, 32, 64):
        model = gridworld_model(l)
        sizes[l] = training_set_size(LinearReward(model), model, reward_bandwidth=0.03, state_bandwidth=0.03,
                                     metric="cosine")
    assert (sizes[4].training_rewards, sizes[4].training_pairs) == (100, 1000)
    assert (sizes[8].training_rewards, sizes[8].training_pairs) == (100, 1000)
    # m grows like S beyond the floor: 2 S / f pairs
    f = sizes[64].kernel_share
    assert 0.15 < f < 0.3
    assert sizes[64].training_pairs == math.ceil(2 * 4096 / f)
    assert sizes[64].training_pairs / sizes[32].training_pairs == pytest.approx(4.0, rel=1e-3)
    model = gridworld_model(16)
    rbf = make_reward_family("features", model, features=FeatureSpec("rbf", 4, 0.25))
    four = training_set_size(rbf, model, reward_bandwidth=0.03, state_bandwidth=0.03, metric="cosine")
    assert four.kernel_share < sizes[64].kernel_share and four.training_rewards > 100  # d = 4: fewer neighbours
    wide = training_set_size(rbf, model, reward_bandwidth=0.03, state_bandwidth=1.0, metric="cosine")
    assert wide.kernel_cells == 4.0 and wide.training_pairs < four.training_pairs
    boltz = training_set_size(rbf, model, reward_bandwidth=0.03, state_bandwidth=0.03, metric="cosine",
                              agent="boltzmann")
    assert boltz.training_pairs == pytest.approx(5 * four.training_pairs, rel=1e-3)


def _dense_return(model, policy, reward):
    """rho0^T (I - gamma P_pi)^-1 R by one unbatched dense solve (the reference)."""
    P_pi = torch.einsum("sa,sat->st", policy, model.transitions)
    V = torch.linalg.solve(torch.eye(model.n_states, dtype=torch.float64) - model.gamma * P_pi, reward)
    return float(model.start_distribution @ V)


@pytest.mark.parametrize("size, slip", [(3, 0.0), (5, 0.0), (4, 0.2)])
def test_iterative_evd_equals_dense_evd(size, slip):
    from kdbirl.mdp.planning import greedy_policy, value_iteration

    model = gridworld_model(size, slip=slip)
    gen = torch.Generator().manual_seed(size)
    truth = torch.rand(model.n_states, generator=gen, dtype=torch.float64)
    estimates = torch.rand(6, model.n_states, generator=gen, dtype=torch.float64)
    estimates[0] = truth  # EVD 0
    estimates[1] = 0.0  # constant: the uniform policy
    best = _dense_return(model, greedy_policy(value_iteration(model, truth).q_values), truth)
    dense = torch.tensor([best - _dense_return(model, greedy_policy(value_iteration(model, r).q_values), truth)
                          for r in estimates], dtype=torch.float64).clamp_min(0.0)
    iterative = metrics.evd(model, truth, estimates)
    torch.testing.assert_close(iterative, dense, rtol=0, atol=1e-8)
    assert metrics.posterior_evd(model, truth, estimates) == pytest.approx(float(dense.mean()), abs=1e-8)
    uniform = torch.full((model.n_states, model.n_actions), 1 / model.n_actions, dtype=torch.float64)
    gap = best - _dense_return(model, uniform, truth)
    torch.testing.assert_close(metrics.normalized_evd(model, truth, estimates), dense / gap, rtol=0, atol=1e-8)


def test_spread_order_prefixes_cover_the_whole_array():
    from kdbirl.metrics.policy import _spread_order

    order = _spread_order(16)
    assert sorted(order.tolist()) == list(range(16))
    assert order[:4].tolist() == [0, 8, 4, 12]
    assert sorted(_spread_order(100).tolist()) == list(range(100))


def test_adaptive_posterior_evd_stops_at_its_standard_error_and_records_it():
    model = gridworld_model(6)
    family = make_reward_family("features", model, features=FeatureSpec(kind="rbf", count=4, width=0.25))
    gen = torch.Generator().manual_seed(0)
    truth = family.rewards(torch.tensor([1.0, -1.0, 0.5, -0.5], dtype=torch.float64))
    # a spread posterior: many distinct EVDs, so the error shrinks with the samples
    theta = torch.tensor([1.0, -1.0, 0.5, -0.5], dtype=torch.float64) + 0.6 * torch.randn(400, 4, generator=gen)
    samples = family.rewards(theta)
    exact = metrics.posterior_evd_estimate(model, truth, samples, max_samples=400)
    assert exact.samples == 400 and exact.value == pytest.approx(metrics.posterior_evd(model, truth, samples, max_samples=400))
    est = metrics.posterior_evd_estimate(model, truth, samples, max_samples=400, rel_se=0.2)
    assert est.samples % 16 == 0 and 16 <= est.samples < 400
    assert est.solves <= 4 * est.samples  # the used ones, and any solved ahead
    assert est.standard_error <= 0.2 * est.value  # the stopping rule
    assert abs(est.value - exact.value) <= 4 * est.standard_error  # and the error it states is honest
    again = metrics.posterior_evd_estimate(model, truth, samples, max_samples=400, rel_se=0.2)
    assert again == est  # same input, same number
    # a posterior on the truth itself: every EVD 0, the first block settles it
    flat = metrics.posterior_evd_estimate(model, truth, truth.expand(50, -1), rel_se=0.01)
    assert (flat.value, flat.standard_error, flat.samples, flat.solves) == (0.0, 0.0, 16, 1)
    single = metrics.posterior_evd_estimate(model, truth, samples[:1], rel_se=0.1)  # no spread to estimate
    assert (single.samples, single.standard_error) == (1, 0.0)
    with pytest.raises(ValueError, match="rel_se: got 0"):
        metrics.posterior_evd_estimate(model, truth, samples, rel_se=0.0)


@pytest.mark.parametrize("slip", [0.0, 0.2])
def test_solving_ahead_leaves_the_adaptive_posterior_evd_unchanged(monkeypatch, slip):
    """The adaptive estimate solves ahead to the count its last standard error predicts, in one
    batch; its checks still come every 16 draws, so value, error and draws used are those of
    solving 16 at a time, in fewer batched solves (deterministic model: the doubling route; slip:
    the low-rank route)."""
    import kdbirl.metrics.policy as policy_metrics

    family = make_reward_family("features", gridworld_model(6), features=FeatureSpec(kind="rbf", count=4, width=0.25))
    gen = torch.Generator().manual_seed(1)
    truth = family.rewards(torch.tensor([1.0, -1.0, 0.5, -0.5], dtype=torch.float64))
    theta = torch.tensor([1.0, -1.0, 0.5, -0.5], dtype=torch.float64) + 0.25 * torch.randn(300, 4, generator=gen)
    samples = family.rewards(theta)
    calls = {"n": 0}
    for name in ("optimal_policies_near", "optimal_policies"):
        def counted(*args, _f=getattr(policy_metrics, name), **kwargs):
            calls["n"] += 1
            return _f(*args, **kwargs)
        monkeypatch.setattr(policy_metrics, name, counted)
    runs = {}
    for ahead in (True, False):
        if not ahead:
            monkeypatch.setattr(policy_metrics, "_solve_ahead", lambda used, *rest: used)
        for rel_se in (0.3, 0.2):
            calls["n"] = 0
            fresh = gridworld_model(6, slip=slip, gamma=0.95)
            est = metrics.posterior_evd_estimate(fresh, truth, samples, max_samples=300, rel_se=rel_se)
            runs[ahead, rel_se] = (est, calls["n"])
    for rel_se in (0.3, 0.2):
        (a, calls_a), (b, calls_b) = runs[True, rel_se], runs[False, rel_se]
        assert a.samples == b.samples and a.samples % 16 == 0 and 16 < a.samples < 300, rel_se
        assert a.value == pytest.approx(b.value, rel=1e-12, abs=1e-12)
        assert a.standard_error == pytest.approx(b.standard_error, rel=1e-9, abs=1e-12)
        assert b.solves <= a.solves <= 4 * (a.samples - 16)
        assert calls_a < calls_b, (rel_se, calls_a, calls_b)


def test_solve_ahead_rule():
    from kdbirl.metrics.policy import _solve_ahead

    assert _solve_ahead(16, 100, float("nan"), float("nan"), 0.05) == 16  # the first block
    assert _solve_ahead(32, 100, 1.0, 0.1, 0.05) == 64  # (0.1 / 0.05)^2 = 4x the 16 checked
    assert _solve_ahead(32, 100, 1.0, 1.0, 0.05) == 64  # at most 4x the draws checked
    assert _solve_ahead(32, 100, 1.0, 0.06, 0.05) == 32  # 23 predicted: the next block only
    assert _solve_ahead(48, 40, 1.0, 1.0, 0.05) == 40  # never past the subsample
    assert _solve_ahead(32, 100, 1.0, 0.1, None) == 32  # no adaptive stop: as asked
    assert _solve_ahead(32, 100, 0.0, 0.1, 0.05) == 32  # a zero estimate predicts nothing


def test_summarize_records_the_adaptive_posterior_evd():
    model = gridworld_model(5)
    family = make_reward_family("features", model, features=FeatureSpec(kind="rbf", count=4, width=0.25))
    gen = torch.Generator().manual_seed(1)
    theta = torch.tensor([1.0, -1.0, 0.5, -0.5], dtype=torch.float64) + 0.5 * torch.randn(200, 4, generator=gen)
    truth = family.rewards(torch.tensor([1.0, -1.0, 0.5, -0.5], dtype=torch.float64))
    post = Posterior("t", param_samples=theta, reward_basis=family.basis)
    plain = metrics.summarize(model, truth, post)
    assert "evd_posterior_se" not in plain
    adaptive = metrics.summarize(model, truth, post, posterior_evd_rel_se=0.1)
    assert adaptive["evd_posterior_samples"] <= 200
    assert adaptive["evd_posterior_se"] <= 0.1 * adaptive["evd_posterior"] or adaptive["evd_posterior_samples"] == 200
    assert {k: v for k, v in adaptive.items() if not k.startswith("evd_posterior")} == \
        {k: v for k, v in plain.items() if not k.startswith("evd_posterior")}
