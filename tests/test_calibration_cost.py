"""The calibration's cheaper parts (issue 25 item 2): the pruned linear-space state kernel, the
leave-one-out expert cache and the training agents as simulated experts."""
from __future__ import annotations

import math

import pytest
import torch

from kdbirl.demos import encode_pairs, training_set
from kdbirl.envs import gridworld_model
from kdbirl.likelihood import CKDELikelihood, merge_training_pairs
from kdbirl.likelihood.kernels import PRUNED_LOG_KERNEL, prune_margin_holds
from kdbirl.pipeline import KDBIRL, KDBIRLSettings
from kdbirl.rewards import FeatureReward, LinearReward

MOVES = torch.tensor([[0, 0], [0, 1], [1, 0], [-1, 0], [0, -1]], dtype=torch.float64)


def lattice_problem(seed: int = 0, K: int = 12, per: int = 15, size: int = 20):
    """Training pairs on a size x size lattice, clustered per reward (far from each other), and expert pairs."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.randint(0, size, (K, 2), generator=g)
    steps = torch.randint(-2, 3, (K, per, 2), generator=g)
    cells = (centres[:, None, :] + steps).clamp(0, size - 1).reshape(-1, 2).double()
    train = torch.cat([cells, MOVES[torch.randint(0, 5, (K * per,), generator=g)]], 1)
    params = torch.randn(K, 3, generator=g, dtype=torch.float64)
    index = torch.arange(K).repeat_interleave(per)
    expert = torch.cat([train[::7], torch.tensor([[size + 30.0, -25.0, 0.0, 1.0]], dtype=torch.float64)])
    return train, params, index, expert


def fit(train, params, index, **kwargs) -> CKDELikelihood:
    kwargs.setdefault("state_bandwidth", 0.03)
    kwargs.setdefault("reward_bandwidth", 0.03)
    return CKDELikelihood.from_merged(merge_training_pairs(train, params, index), **kwargs)


def test_prune_margin_holds_only_for_a_bounded_reward_kernel():
    assert prune_margin_holds("cosine", 0.03) and prune_margin_holds("cosine", 2.0 / 560.0)
    assert not prune_margin_holds("cosine", 0.003)  # 2 / h' = 667: the reward kernel spans more than 560
    assert not prune_margin_holds("euclidean", 0.03) and not prune_margin_holds(lambda a, b: a, 0.03)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pruned_state_kernel_keeps_every_value_of_the_likelihood(seed):
    """Entries are dropped (the clusters are far apart) and no log-likelihood or per-pair value moves."""
    train, params, index, expert = lattice_problem(seed)
    lik = fit(train, params, index)
    exact = lik._state_log_kernel(torch.unique(expert, dim=0), prune=False)
    pruned = lik._state_log_kernel(torch.unique(expert, dim=0), prune=True)
    kept = torch.isfinite(pruned)
    assert (~kept).any()  # the test exercises the dropping
    torch.testing.assert_close(pruned[kept], exact[kept], rtol=1e-13, atol=1e-10)
    gap = exact.amax(1, keepdim=True) - exact
    assert bool((gap[~kept] > -PRUNED_LOG_KERNEL).all())
    rewards = torch.randn(300, 3, generator=torch.Generator().manual_seed(seed + 10), dtype=torch.float64)
    lik.set_expert(expert)
    assert lik._expert_pruned
    value, per_pair = lik(None, rewards), lik.per_pair(None, rewards)
    reference = fit(train, params, index)
    reference._prunes_state_kernel = lambda xs, counts: False  # this instance: the log-space kernel
    reference.set_expert(expert)
    torch.testing.assert_close(value, reference(None, rewards), rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(per_pair, reference.per_pair(None, rewards), rtol=1e-12, atol=1e-9)


def test_the_kernel_is_not_pruned_where_the_reward_kernel_is_unbounded():
    train, params, index, expert = lattice_problem(3)
    x = torch.unique(expert, dim=0)
    for kwargs in ({"reward_metric": "euclidean"}, {"reward_bandwidth": 0.001}):
        lik = fit(train, params, index, **kwargs)
        assert not lik._prunes_state_kernel(x, lik.pair_counts.double())
        assert torch.isfinite(lik._state_log_kernel(x)).all()


def test_a_reward_bandwidth_that_breaks_the_margin_recomputes_a_pruned_cache():
    train, params, index, expert = lattice_problem(4)
    lik = fit(train, params, index)
    lik.set_expert(expert)
    assert not torch.isfinite(lik.expert_log_kernel).all()
    lik.reward_bandwidth = 0.001
    assert torch.isfinite(lik.expert_log_kernel).all()
    fresh = fit(train, params, index, reward_bandwidth=0.001)
    rewards = torch.randn(50, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    torch.testing.assert_close(lik(expert, rewards), fresh(expert, rewards), rtol=1e-12, atol=1e-9)


def radius_route(lik: CKDELikelihood, on: bool) -> CKDELikelihood:
    """This instance's pruned kernel by the radius search (``on``) or by the dense linear route, at any size."""
    lik._radius_min_entries = 0
    lik._radius_route_share = 1.0 if on else -1.0
    return lik


def continuous_problem(seed: int, K: int = 10, per: int = 40, size: float = 60.0, d: int = 4):
    """Training inputs in clusters on a size x size square (continuous coordinates: no distance lands on the
    pruning threshold), expert inputs near them and a few far from every training input."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(K, d, generator=g, dtype=torch.float64) * size
    train = (centres[:, None, :] + 3.0 * torch.randn(K, per, d, generator=g, dtype=torch.float64)).reshape(-1, d)
    params = torch.randn(K, 3, generator=g, dtype=torch.float64)
    index = torch.arange(K).repeat_interleave(per)
    near = train[torch.randint(0, K * per, (60,), generator=g)] + 2.0 * torch.randn(60, d, generator=g, dtype=torch.float64)
    far = size + 20.0 + 30.0 * torch.rand(5, d, generator=g, dtype=torch.float64)
    return train, params, index, torch.cat([near, far])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_radius_route_equals_the_dense_pruned_kernel(seed):
    """The radius search (kernels._radius_state_log_kernel) against the dense linear route and the log-space
    kernel: the same -inf pattern, the same values to 1e-10 relative, the same nearest kernel values."""
    train, params, index, expert = continuous_problem(seed, d=2 + seed % 3)
    h = (0.03, 0.5, 2.0, 0.2)[seed]
    x = torch.unique(expert, dim=0)
    radius, dense = (radius_route(fit(train, params, index, state_bandwidth=h), on) for on in (True, False))
    got, got_near = radius._state_log_kernel(x, nearest=True)
    want, want_near = dense._state_log_kernel(x, nearest=True)
    exact = dense._state_log_kernel(x, prune=False)
    kept = torch.isfinite(want)
    assert (~kept).any() and kept.sum() > x.shape[0]  # both dropped and kept entries are tested
    assert torch.equal(torch.isfinite(got), kept)
    torch.testing.assert_close(got[kept], want[kept], rtol=1e-10, atol=0.0)
    torch.testing.assert_close(got[kept], exact[kept], rtol=1e-10, atol=0.0)
    torch.testing.assert_close(got_near, want_near, rtol=1e-10, atol=1e-10)


def test_the_radius_route_in_chunks_and_in_the_caches_gives_the_same_likelihood():
    """A small memory budget (many chunks), the leave-one-out rows and the conditional density's rows."""
    train, params, index, expert = continuous_problem(5)
    rewards = torch.randn(50, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    leave = torch.arange(expert.shape[0]) % 10 - 1
    for kwargs, leave_out in (({}, None), ({}, leave), ({"conditional": True, "action_dims": 2}, None)):
        values = []
        for on in (True, False):
            lik = radius_route(fit(train, params, index, state_bandwidth=0.3, memory_budget_bytes=2**14, **kwargs), on)
            lik.set_expert(expert, leave_out=leave_out)
            values.append((lik(None, rewards), lik.per_pair(None, rewards)))
        assert torch.isfinite(values[0][0]).all()
        for got, want in zip(*values):
            torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-9)


def test_the_radius_route_is_taken_only_where_the_kernel_reaches_few_inputs():
    train, params, index, expert = continuous_problem(7, K=20, per=60, size=200.0)
    x = torch.unique(expert, dim=0)
    for h, taken in ((0.03, True), (20.0, False)):  # reach sqrt(1400 h): 6.5 (a few % of the inputs), 167 (all)
        lik = fit(train, params, index, state_bandwidth=h)
        lik._radius_min_entries = 0
        prepared = train - train.mean(0)
        tree, per_row = lik._radius_tree(x - train.mean(0), prepared, -0.5 / h)
        assert (tree is not None) == taken and (per_row > 0) == taken
    cosine = fit(train, params, index, state_metric="cosine")
    cosine._radius_min_entries = 0
    assert cosine._radius_tree(x, train, -0.5 / 0.03) == (None, 0.0)
    small = fit(train, params, index)  # 65 x 1200 entries: under _radius_min_entries, the dense route
    assert small._radius_tree(x - train.mean(0), train - train.mean(0), -0.5 / 0.03) == (None, 0.0)


@pytest.mark.parametrize("metric", ["cosine", "euclidean"])
def test_leave_out_equals_the_ckde_fitted_without_that_agent(metric):
    train, params, index, expert = lattice_problem(5, K=8)
    x = torch.cat([expert, expert[:4]])  # a pair twice, under different agents below
    leave = torch.randint(-1, 8, (x.shape[0],), generator=torch.Generator().manual_seed(6))
    leave[-4:] = (leave[:4] + 1) % 8
    lik = fit(train, params, index, reward_metric=metric, state_bandwidth=0.5)
    lik.set_expert(x, leave_out=leave)
    rewards = torch.randn(40, 3, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    per_pair = lik.per_pair(None, rewards)
    for k in range(-1, 8):  # k: a row of lik.training_rewards (they are sorted), the agent whose reward it is
        agent = -1 if k < 0 else int(torch.nonzero((params == lik.training_rewards[k]).all(1)).reshape(-1)[0])
        keep = index != agent
        without = fit(train[keep], params, index[keep], reward_metric=metric, state_bandwidth=0.5)
        at = leave == k
        if at.any():
            ref = without.per_pair(x[at], rewards)
            torch.testing.assert_close(per_pair[:, at], ref, rtol=1e-12, atol=1e-11)
    torch.testing.assert_close(lik(None, rewards), per_pair.sum(1), rtol=1e-12, atol=1e-9)
    lik(x, rewards)  # the same inputs passed again are scored plainly, not with the cache's leave_out
    plain = fit(train, params, index, reward_metric=metric, state_bandwidth=0.5)
    torch.testing.assert_close(lik(x, rewards), plain(x, rewards), rtol=1e-12, atol=1e-9)


def test_leave_out_survives_a_state_bandwidth_change():
    train, params, index, expert = lattice_problem(8, K=6)
    leave = torch.arange(expert.shape[0]) % 6
    lik = fit(train, params, index)
    lik.set_expert(expert, leave_out=leave)
    lik.state_bandwidth = 0.4
    again = fit(train, params, index, state_bandwidth=0.4)
    again.set_expert(expert, leave_out=leave)
    rewards = torch.randn(20, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    torch.testing.assert_close(lik.per_pair(None, rewards), again.per_pair(None, rewards), rtol=1e-12, atol=1e-11)


@pytest.mark.parametrize("leave_out, fragment", [
    (torch.full((3,), 0.5), "leave_out: got a torch.float32"),
    (torch.zeros(2, dtype=torch.long), "expected [3] integers"),
    (torch.tensor([0, 1, 9]), "expected -1 (none) or a training reward index in [0, 4)"),
    (torch.tensor([0, -2, 1]), "got values in [-2, 1]"),
    (torch.tensor([True, False, True]), "leave_out: got a torch.bool"),
])
def test_bad_leave_out_is_one_value_error(leave_out, fragment):
    train, params, index, _ = lattice_problem(9, K=4)
    lik = fit(train, params, index)
    with pytest.raises(ValueError) as err:
        lik.set_expert(train[:3], leave_out=leave_out)
    assert fragment in str(err.value) and "\n" not in str(err.value)


def test_leave_out_is_refused_with_one_agent():
    train, params, index, _ = lattice_problem(10, K=4)
    one = fit(train[:15], params[:1], index[:15])
    with pytest.raises(ValueError, match="leave_out: got a training reward to leave out"):
        one.set_expert(train[:3], leave_out=torch.zeros(3, dtype=torch.long))
    one.set_expert(train[:3], leave_out=torch.full((3,), -1))  # nothing left out: fine


# ----------------------------------------------------------------------------- the calibration


def small_kdbirl(seed: int = 0, **settings):
    model = gridworld_model(6)
    family = LinearReward(model)
    kd = KDBIRL(model, family, horizon=8, inference="grid", training_rewards=30, training_pairs=600, **settings)
    kd.fit_likelihood(seed=seed, show_progress=False)
    return kd


def test_training_agents_are_the_simulated_experts_with_their_first_pairs():
    from kdbirl.likelihood.tempering import training_simulations

    kd = small_kdbirl()
    ts, lik = kd.training_data, kd.likelihood
    truths, pairs, owner, columns = training_simulations(lik, ts, 5, 12)
    assert torch.equal(owner, torch.arange(5).repeat_interleave(12))
    assert torch.equal(truths, ts.reward_params[:5])
    assert torch.equal(lik.training_rewards[columns], ts.reward_params[:5])
    for k in range(5):
        block = torch.nonzero(ts.reward_index == k).reshape(-1)[:12]
        assert torch.equal(pairs.states[owner == k], ts.pairs.states[block])
        assert torch.equal(pairs.actions[owner == k], ts.pairs.actions[block])
    assert training_simulations(lik, ts, 5, 21) is None  # 20 pairs per agent: too few
    other = training_set(kd.model, kd.family, 30, 600, horizon=8, seed=1, show_progress=False)
    assert training_simulations(lik, other, 5, 12) is None  # not this likelihood's training set


@pytest.mark.parametrize("likelihood", ["joint", "conditional"])
def test_training_truths_leave_each_agent_out_and_solve_only_the_rest(monkeypatch, likelihood):
    """J = 40 > K = 30: 10 fresh solves; each training set's truth log-likelihood is the CKDE's
    (joint or conditional) refitted without its agent."""
    import kdbirl.likelihood.tempering as tempering

    kd = small_kdbirl(1, likelihood=likelihood)
    assert kd.likelihood.conditional == (likelihood == "conditional")
    solved = []
    policy = tempering.agent_policy
    monkeypatch.setattr(tempering, "agent_policy", lambda m, r, *a, **k: solved.append(r.shape[0]) or policy(m, r, *a, **k))
    captured = {}
    search = tempering.search_tau
    monkeypatch.setattr(tempering, "search_tau", lambda d, t, *a: captured.update(d=d, t=t) or search(d, t, *a))
    result = tempering.calibrate_tempering(kd.likelihood, kd.model, kd.family, expert_pairs=12, horizon=8,
                                           simulations=40, design_points=256, seed=3, training=kd.training_data)
    assert solved == [10] and result.simulations == 40 and 0 < result.tau <= 10
    ts = kd.training_data
    inputs = encode_pairs(kd.model, ts.pairs.states, ts.pairs.actions, "coords_move")
    for k in (0, 7, 29):
        block = torch.nonzero(ts.reward_index == k).reshape(-1)[:12]
        keep = ts.reward_index != k
        density = {"conditional": True, "action_dims": kd.likelihood.action_dims} if kd.likelihood.conditional else {}
        without = CKDELikelihood.from_merged(merge_training_pairs(inputs[keep], ts.reward_params, ts.reward_index[keep]),
                                             state_bandwidth=kd.likelihood.state_bandwidth,
                                             reward_bandwidth=kd.likelihood.reward_bandwidth, **density)
        value = without(inputs[block], ts.reward_params[k])
        assert float(captured["t"][k]) == pytest.approx(float(value), rel=1e-12, abs=1e-9)


def test_a_training_argument_that_is_no_training_set_is_one_value_error():
    from kdbirl.likelihood.tempering import calibrate_tempering

    kd = small_kdbirl(3)
    with pytest.raises(ValueError, match="training: got a dict, expected a kdbirl.demos.TrainingSet or None"):
        calibrate_tempering(kd.likelihood, kd.model, kd.family, expert_pairs=10, horizon=8, simulations=10,
                            design_points=16, training={"reward_params": 1})


def test_calibration_truths_setting_picks_the_route(monkeypatch):
    import kdbirl.likelihood.tempering as tempering

    seen = []
    calibrate = tempering.calibrate_tempering
    monkeypatch.setattr("kdbirl.pipeline.calibrate_tempering",
                        lambda *a, **k: seen.append(k["training"]) or calibrate(*a, **k))
    agents = []
    monkeypatch.setattr("kdbirl.pipeline.calibrate_tempering",
                        lambda *a, **k: seen.append(k["training"]) or agents.append(k.get("training_agents"))
                        or calibrate(*a, **k))
    for truths in ("prior", "training", "fresh"):
        kd = small_kdbirl(2, calibration_truths=truths, calibration_sims=20, calibration_points=64)
        kd.calibrate(10, seed=0)
    assert seen[0] is None and seen[1] is not None and seen[2] is not None
    assert agents == [None, None, 0]  # fresh: the training set's stream, but no agent as a truth
    with pytest.raises(ValueError, match="calibration_truths"):
        KDBIRLSettings(calibration_truths="leave-one-out")
    assert KDBIRLSettings().calibration_truths is None
    assert small_kdbirl(2).calibration_truths == "training"


def test_the_pruned_kernel_gives_the_same_calibration(monkeypatch):
    """Feature reward on a 12 x 12 grid (cosine, h' = 0.03): the same tau, coverages and ESS to rounding."""
    from kdbirl.likelihood.tempering import calibrate_tempering
    from kdbirl.rewards import FeatureSpec, feature_matrix

    model = gridworld_model(12)
    family = FeatureReward(feature_matrix(model, FeatureSpec(kind="rbf", count=4, width=0.25)))
    kd = KDBIRL(model, family, horizon=24, inference="smc", training_rewards=40, training_pairs=2000)
    kd.fit_likelihood(seed=0, show_progress=False)
    options = dict(expert_pairs=30, horizon=24, simulations=60, design_points=512, seed=0)
    pruned = calibrate_tempering(kd.likelihood, model, family, **options)
    monkeypatch.setattr(CKDELikelihood, "_prunes_state_kernel", lambda self, xs, counts: False)
    exact = calibrate_tempering(kd.likelihood, model, family, **options)
    assert pruned.tau == exact.tau and pruned.coverage_90 == exact.coverage_90
    assert pruned.coverage_error == pytest.approx(exact.coverage_error, abs=1e-12)
    assert pruned.min_design_ess == pytest.approx(exact.min_design_ess, rel=1e-9)
    assert isinstance(family, FeatureReward) and math.isfinite(pruned.tau)


@pytest.mark.parametrize("shape, values", [((500, 4), 3), ((1, 3), 5), ((200, 1), 4), ((300, 2), 1000), ((50, 6), 2)])
def test_unique_rows_equals_torch_unique_over_rows(shape, values):
    from kdbirl.likelihood.pairs import unique_rows

    g = torch.Generator().manual_seed(shape[0])
    x = (torch.randint(0, values, shape, generator=g).double() - values / 2) / 3
    expected = torch.unique(x, dim=0, return_inverse=True, return_counts=True)
    for got, want in zip(unique_rows(x), expected):
        assert torch.equal(got, want)


def test_merged_pairs_are_those_of_the_row_unique_construction():
    """The merge's combination keys give the combinations torch.unique over (input, reward) rows gives."""
    train, params, index, _ = lattice_problem(11, K=9)
    merged = merge_training_pairs(train, params, index)
    u, inp = torch.unique(train, dim=0, return_inverse=True)
    p, rew = torch.unique(params, dim=0, return_inverse=True)
    combos, counts = torch.unique(torch.stack([inp, rew[index]], 1), dim=0, return_counts=True)
    assert torch.equal(merged.unique_inputs, u) and torch.equal(merged.rewards, p)
    assert torch.equal(merged.pair_input_index, combos[:, 0]) and torch.equal(merged.pair_reward_index, combos[:, 1])
    assert torch.equal(merged.pair_counts, counts)


def test_with_a_training_set_no_fresh_truth_is_a_training_reward(monkeypatch):
    """Without it, the fit's seed (also the training set's) makes the first K truths the training rewards."""
    import kdbirl.likelihood.tempering as tempering

    kd = small_kdbirl(4)  # 20 pairs per agent: with n = 25 the agents cannot serve, every truth is fresh
    drawn = []
    simulate = tempering.simulate_experts
    monkeypatch.setattr(tempering, "simulate_experts", lambda m, r, *a, **k: drawn.append(r) or simulate(m, r, *a, **k))
    options = dict(expert_pairs=25, horizon=8, simulations=40, design_points=64, seed=4)
    tempering.calibrate_tempering(kd.likelihood, kd.model, kd.family, **options)
    tempering.calibrate_tempering(kd.likelihood, kd.model, kd.family, **options, training=kd.training_data)
    training_rewards = kd.family.rewards(kd.training_data.reward_params)
    assert torch.equal(drawn[0][:30], training_rewards)  # the default protocol: the same draws (docs/calibration.md)
    assert drawn[1].shape[0] == 40
    assert not (drawn[1][:, None, :] == training_rewards[None]).all(-1).any()


# ----------------------------------------------------------------------------- the folded set sums


def _random_sets(n: int, J: int, seed: int):
    import scipy.sparse as sp

    g = torch.Generator().manual_seed(seed)
    counts = (torch.rand(J, n, generator=g) < 0.3).double() * torch.randint(1, 4, (J, n), generator=g).double()
    return sp.csr_matrix(counts.numpy()), counts


@pytest.mark.parametrize("kind", ["joint", "conditional", "leave_out"])
def test_set_log_likelihoods_equal_the_per_pair_sums(kind):
    train, params, index, expert = lattice_problem(4)
    lik = fit(train, params, index, **({"conditional": True, "action_dims": 2} if kind == "conditional" else {}))
    x = torch.unique(expert, dim=0)
    if kind == "leave_out":
        leave = torch.arange(x.shape[0]) % (params.shape[0] + 1) - 1  # -1: none left out
        lik.set_expert(x, leave_out=leave)
    else:
        lik.set_expert(x)
    weights, counts = _random_sets(x.shape[0], 7, 5)
    rewards = torch.randn(50, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    folded = lik.set_log_likelihoods(rewards, weights)
    direct = lik.per_pair(None, rewards) @ counts.T
    finite = torch.isfinite(direct)
    assert folded.shape == (50, 7) and torch.equal(finite, torch.isfinite(folded))
    torch.testing.assert_close(folded[finite], direct[finite], rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="weights: got shape"):
        lik.set_log_likelihoods(rewards, weights[:, :-1])


def test_the_folded_set_sums_give_the_same_calibration():
    from kdbirl.likelihood.tempering import calibrate_tempering

    class PerPairOnly:  # the CKDE's interface without the folded sums (as sbi's cell likelihood)
        def __init__(self, inner):
            self._inner = inner

        def __getattr__(self, name):
            if name == "set_log_likelihoods":
                raise AttributeError(name)
            return getattr(self._inner, name)

    kd = small_kdbirl(2)
    options = dict(expert_pairs=12, horizon=8, simulations=40, design_points=256, seed=4, training=kd.training_data)
    folded = calibrate_tempering(kd.likelihood, kd.model, kd.family, **options)
    plain = calibrate_tempering(PerPairOnly(kd.likelihood), kd.model, kd.family, **options)
    assert folded.tau == plain.tau and folded.coverage_90 == plain.coverage_90
    assert folded.coverage_error == pytest.approx(plain.coverage_error, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("agent, setting, expected", [("optimal", None, "once"), ("boltzmann", None, "count"),
                                                      ("optimal", "count", "count"), ("boltzmann", "once", "once")])
def test_repeats_default_is_per_agent_and_reaches_the_calibration(monkeypatch, agent, setting, expected):
    """``repeats: None``: the optimal agent's repeated choice says nothing new (``once``), a Boltzmann
    agent's is a fresh draw (``count``); the calibration's simulated sets are scored the same way."""
    import kdbirl.likelihood.tempering as tempering

    seen = []
    calibrate = tempering.calibrate_tempering
    monkeypatch.setattr("kdbirl.pipeline.calibrate_tempering",
                        lambda *a, **k: seen.append(k.get("repeats", "count")) or calibrate(*a, **k))
    kw = {} if setting is None else {"repeats": setting}
    kd = small_kdbirl(2, agent=agent, calibration_sims=20, calibration_points=64, **kw)
    assert KDBIRLSettings().repeats is None and kd.repeats == expected
    kd.calibrate(10, seed=0)
    assert seen == [expected]
