import pytest
import torch
from hypothesis import given, settings, strategies as st

from baselines.maxent import (
    ExpertStatistics, MaxEntMethod, discounted_visits, expected_feature_counts, log_likelihood, reward_gradient,
    soft_value_iteration,
)
from kdbirl.demos import Demonstrations, expert_demonstrations
from kdbirl.envs import gridworld_model
from kdbirl.methods import Problem, get_method, register_method
from kdbirl.metrics import normalized_evd, summarize
from kdbirl.posterior import Posterior
from kdbirl.rewards import FeatureReward, LinearReward, NonparametricReward, rbf_features


@pytest.fixture(autouse=True)
def _registered():
    # the entry point in setup.cfg is read from the installed metadata; register in code as well
    register_method("maxent", MaxEntMethod)


def _expert(model, reward, n=60, horizon=8, seed=0, agent="optimal", alpha=1.0):
    return expert_demonstrations(model, reward, n, horizon=horizon, agent=agent, alpha=alpha, seed=seed)


def _fd_gradient(f, x, eps=1e-5):
    eye = torch.eye(x.shape[-1], dtype=torch.float64)
    return torch.stack([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in eye])


# --- the numerical core ---------------------------------------------------------------------------

@pytest.mark.parametrize("slip,alpha", [(0.0, 1.0), (0.2, 2.5)])
def test_reward_gradient_matches_finite_differences_of_the_soft_log_likelihood(slip, alpha):
    model = gridworld_model(3, slip=slip, gamma=0.9)
    reward = torch.rand(9, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    expert = ExpertStatistics.from_demonstrations(model, _expert(model, reward, n=25, horizon=5))

    def loglik(r):
        return log_likelihood(soft_value_iteration(model, r[None], alpha=alpha, tol=1e-13), expert, alpha)[0]

    soft = soft_value_iteration(model, reward[None], alpha=alpha, tol=1e-13)
    exact = reward_gradient(model, soft, expert, alpha, tol=1e-13)[0]
    assert torch.allclose(exact, _fd_gradient(loglik, reward), atol=1e-6, rtol=0)
    assert abs(float(exact.sum())) < 1e-9  # a constant added to every state changes no policy


@pytest.mark.parametrize("prior", ["uniform", "gaussian"])
def test_parameter_gradient_of_the_objective_matches_finite_differences(prior):
    model = gridworld_model(4, slip=0.1, gamma=0.9)
    family = FeatureReward(rbf_features(model.state_coords, 4, 0.3))
    truth = torch.tensor([0.7, -0.4, 0.2, -0.9], dtype=torch.float64)
    problem = Problem(model, family, _expert(model, family.rewards(truth)), horizon=8)
    method = MaxEntMethod({"prior": prior, "prior_scale": 0.5, "planning_tol": 1e-13, "alpha": 3.0})
    theta = torch.tensor([[0.3, 0.1, -0.2, 0.5]], dtype=torch.float64)
    value, grad, _ = method.objective(problem, theta)
    fd = _fd_gradient(lambda t: method.objective(problem, t[None])[0][0], theta[0])
    assert torch.allclose(grad[0], fd, atol=1e-7, rtol=0)


def test_soft_values_satisfy_the_soft_bellman_equation_and_the_policy_is_a_distribution():
    model = gridworld_model(4, slip=0.3, gamma=0.95)
    rewards = torch.randn(3, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    soft = soft_value_iteration(model, rewards, alpha=2.0, tol=1e-12)
    P = model.transitions
    q = rewards[:, :, None] + 0.95 * torch.einsum("sat,kt->ksa", P, soft.values)
    assert torch.allclose(soft.q_values, q, atol=1e-10)
    assert torch.allclose(soft.values, torch.logsumexp(2.0 * q, -1) / 2.0, atol=1e-10)
    assert torch.allclose(soft.policy.sum(-1), torch.ones(3, 16, dtype=torch.float64))


def test_discounted_visits_solve_the_occupancy_system():
    model = gridworld_model(3, slip=0.2, gamma=0.8)
    policy = torch.softmax(torch.randn(2, 9, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(2)), -1)
    start = torch.randn(2, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(3))  # signed
    visits = discounted_visits(model, policy, start, tol=1e-13)
    P_pi = torch.einsum("ksa,sat->kst", policy, model.transitions)
    exact = torch.linalg.solve((torch.eye(9, dtype=torch.float64) - 0.8 * P_pi).transpose(-1, -2), start)
    assert torch.allclose(visits, exact, atol=1e-10)
    counts = expected_feature_counts(model, policy, torch.ones(9, 1, dtype=torch.float64), tol=1e-13)
    assert torch.allclose(counts, torch.full((2, 1), 1 / (1 - 0.8), dtype=torch.float64))


def _random_stochastic_model(S=12, A=4, seed=0, gamma=0.95):
    """A dense random stochastic model with some successors impossible and one masked action per state."""
    from kdbirl.mdp.model import TabularMDP

    gen = torch.Generator().manual_seed(seed)
    P = torch.rand(S, A, S, generator=gen, dtype=torch.float64)
    P = torch.where(P > 0.6, P, torch.zeros(()))  # sparse rows, as an estimated model's
    P[:, :, 0] += 1e-3  # no empty row
    P = P / P.sum(-1, keepdim=True)
    mask = torch.ones(S, A, dtype=torch.bool)
    mask[torch.arange(S), torch.randint(A, (S,), generator=gen)] = False
    coords = torch.randn(S, 2, generator=gen, dtype=torch.float64)
    return TabularMDP(P, gamma, torch.full((S,), 1 / S, dtype=torch.float64), coords, coords.clone(),
                      action_mask=mask)


@pytest.mark.parametrize("model", [_random_stochastic_model(), gridworld_model(4, slip=0.3, gamma=0.9)],
                         ids=["random-masked", "slip-grid"])
def test_visits_csr_route_sums_the_padded_routes_series(model):
    """The CSR route (the default) against the padded route it replaced: the same series, so the
    same values up to the rounding of the sums' order (1e-12 here), and both within tol of the solve."""
    S = model.n_states
    rewards = torch.randn(3, S, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    policy = soft_value_iteration(model, rewards, alpha=2.0, tol=1e-12).policy  # [3, S, A], masked actions 0
    start = torch.randn(3, S, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    csr = discounted_visits(model, policy, start, tol=1e-9)
    padded = discounted_visits(model, policy, start, tol=1e-9, route="padded")
    assert torch.allclose(csr, padded, rtol=0, atol=1e-12)
    P_pi = torch.einsum("ksa,sat->kst", policy, model.transitions.to(torch.float64))
    exact = torch.linalg.solve((torch.eye(S, dtype=torch.float64) - model.gamma * P_pi).transpose(-1, -2), start)
    assert float((csr - exact).abs().sum(-1).max()) < 1e-9  # the stated L1 tolerance


@settings(max_examples=30, deadline=None)
@given(st.one_of(st.text(max_size=8), st.none(), st.integers()))
def test_visits_accept_exactly_the_two_routes(route):
    model = gridworld_model(2, gamma=0.9)
    policy = torch.full((1, 4, 5), 0.2, dtype=torch.float64)
    start = torch.ones(4, dtype=torch.float64)
    if route in ("csr", "padded"):
        visits = discounted_visits(model, policy, start, route=route)
        assert torch.allclose(visits.sum(), torch.tensor(4 / (1 - 0.9), dtype=torch.float64))
    else:
        with pytest.raises(ValueError, match=r"^route: got .*, expected 'csr' or 'padded'$"):
            discounted_visits(model, policy, start, route=route)


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4), st.floats(0.2, 5.0))
def test_log_likelihood_is_never_above_zero_and_its_gradient_sums_to_zero(reward, alpha):
    model = gridworld_model(2, gamma=0.9)
    r = torch.tensor(reward, dtype=torch.float64)
    demos = Demonstrations(torch.tensor([0, 1, 2, 3]), torch.tensor([1, 2, 0, 4]), torch.tensor([1, 3, 2, 3]),
                           torch.tensor([2, 0, 4, -1]), torch.zeros(4, dtype=torch.long))
    expert = ExpertStatistics.from_demonstrations(model, demos)
    soft = soft_value_iteration(model, r[None], alpha=alpha, tol=1e-12)
    assert float(log_likelihood(soft, expert, alpha)[0]) <= 1e-12
    assert abs(float(reward_gradient(model, soft, expert, alpha, tol=1e-12).sum())) < 1e-8


# --- the method ---------------------------------------------------------------------------------------

def test_point_estimate_recovers_the_linear_reward_on_a_4x4_grid():
    model = gridworld_model(4, gamma=0.9)
    family = LinearReward(model)
    truth = torch.tensor([0.8, -0.5], dtype=torch.float64)
    problem = Problem(model, family, _expert(model, family.rewards(truth)), horizon=8)
    posterior = get_method("maxent")().fit(problem, seed=0, show_progress=False)
    assert posterior.point_estimate and posterior.num_samples == 1
    assert posterior.diagnostics["converged"]
    cosine = torch.nn.functional.cosine_similarity(posterior.mean_params, truth, dim=0)
    assert cosine > 0.95
    assert normalized_evd(model, family.rewards(truth), posterior.mean_reward) < 0.05


def test_nonparametric_estimate_puts_the_goal_highest_and_acts_like_the_expert():
    model = gridworld_model(4, gamma=0.9)
    reward = torch.zeros(16, dtype=torch.float64)
    reward[15] = 1.0
    problem = Problem(model, NonparametricReward(16), _expert(model, reward, n=80, agent="boltzmann", alpha=5.0),
                      horizon=8)
    posterior = MaxEntMethod({"alpha": 5.0, "max_iter": 300}).fit(problem, seed=0, show_progress=False)
    assert int(posterior.mean_reward.argmax()) == 15
    assert normalized_evd(model, reward, posterior.mean_reward) < 0.1


def test_same_seed_same_estimate_and_restarts_use_the_seed():
    model = gridworld_model(4, gamma=0.9)
    family = FeatureReward(rbf_features(model.state_coords, 4, 0.3))
    truth = torch.tensor([0.5, -1.0, 0.3, 0.1], dtype=torch.float64)
    problem = Problem(model, family, _expert(model, family.rewards(truth), n=30), horizon=8)
    settings_ = {"num_restarts": 3, "max_iter": 30}
    a, b = (MaxEntMethod(settings_).fit(problem, seed=4, show_progress=False) for _ in range(2))
    c = MaxEntMethod(settings_).fit(problem, seed=5, show_progress=False)
    assert torch.equal(a.param_samples, b.param_samples)
    assert a.diagnostics["restart_objectives"] == b.diagnostics["restart_objectives"]
    assert a.diagnostics["restart_objectives"][1:] != c.diagnostics["restart_objectives"][1:]


def test_point_estimate_metrics_leave_coverage_blank_and_survive_a_round_trip(tmp_path):
    model = gridworld_model(3, gamma=0.9)
    family = LinearReward(model)
    truth = torch.tensor([1.0, 0.5], dtype=torch.float64)
    problem = Problem(model, family, _expert(model, family.rewards(truth), n=20, horizon=6), horizon=6)
    posterior = MaxEntMethod({"max_iter": 20}).fit(problem, seed=0, show_progress=False)
    metrics = summarize(model, family.rewards(truth), posterior, true_params=truth)
    assert metrics["coverage_90"] is None and metrics["nevd"] >= 0.0 and metrics["cosine"] > 0.9
    posterior.save(tmp_path / "maxent.safetensors")
    loaded = Posterior.load(tmp_path / "maxent.safetensors")
    assert loaded.point_estimate and torch.equal(loaded.param_samples, posterior.param_samples)
    with pytest.raises(ValueError, match="point_estimate"):
        Posterior("x", reward_samples=torch.zeros(2, 3), point_estimate=True)


def test_sbc_leaves_the_point_estimate_out():
    from kdbirl.studies.sbc import is_point_estimate

    assert is_point_estimate("maxent@fast") and not is_point_estimate("birl")


# --- bad input -------------------------------------------------------------------------------------

@pytest.mark.parametrize("field,value", [("lr", 0.0), ("alpha", -1.0), ("max_iter", 0), ("grad_tol", 0.0),
                                         ("num_restarts", 0), ("prior", "laplace"), ("prior_scale", 0.0)])
def test_bad_settings_fail_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        MaxEntMethod({field: value})


def test_demonstrations_out_of_range_fail_naming_the_field():
    model = gridworld_model(2)
    bad = Demonstrations(torch.tensor([0, 7]), torch.tensor([0, 1]), torch.tensor([0, 1]), torch.tensor([-1, -1]),
                         torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="expert.*states"):
        MaxEntMethod().fit(Problem(model, NonparametricReward(4), bad, horizon=2), show_progress=False)


def test_harness_run_and_report_table_show_accuracy_and_leave_coverage_blank(tmp_path):
    from kdbirl.harness import load_results, run_experiment
    from kdbirl.report.tables import metrics_table, timings_table

    cfg = {"name": "maxent-e2e", "seeds": [0], "env": {"size": 3, "gamma": 0.9},
           "reward": {"family": "linear", "true": [1.0, 0.5]}, "demos": {"expert_pairs": 12, "agent": "optimal"},
           "methods": {"maxent": {"max_iter": 30}}, "show_progress": False}
    results = load_results(run_experiment(cfg, tmp_path))
    record = results["runs"][0]["methods"]["maxent"]
    assert record["metrics"]["coverage_90"] is None and record["metrics"]["nevd"] < 0.05
    assert record["runtime_s"]["fit"] > 0 and record["posterior_std_reward"] == [0.0] * 9
    table = metrics_table(results["runs"], ["maxent"])
    assert "| 90% coverage (target 0.9) | — |" in table  # blank, not a number
    assert "nevd" in table.lower()
    assert "fit (s)" in timings_table(results["runs"], ["maxent"])


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(["lr", "grad_tol", "alpha", "planning_tol", "prior_scale"]),
       st.floats(allow_nan=True, allow_infinity=True))
def test_float_settings_accept_exactly_the_positive_finite_values(field, value):
    ok = value == value and abs(value) != float("inf") and value > 0
    if ok:
        assert getattr(MaxEntMethod({field: value}).settings, field) == value
    else:
        with pytest.raises(ValueError, match=field):
            MaxEntMethod({field: value})
