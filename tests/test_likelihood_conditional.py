"""The state-conditional CKDE likelihood (``CKDELikelihood(..., conditional=True)``, issue 27)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kdbirl import io
from kdbirl.likelihood import FORMAT_KIND, FORMAT_VERSION, CKDELikelihood, merge_training_pairs
from kdbirl.likelihood.ckde import UNCOVERED_LOG_KERNEL

MOVES = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=torch.float64)


def random_pairs(n: int, size: int, gen: torch.Generator, scale: float = 1.0) -> torch.Tensor:
    """``[n, 4]`` (x, y, dx, dy) pairs: integer cells scaled by ``scale``, one of five moves."""
    s = torch.randint(0, size * size, (n,), generator=gen)
    a = torch.randint(0, 5, (n,), generator=gen)
    return torch.cat([torch.stack([s // size, s % size], 1).double() * scale, MOVES[a]], 1)


def problem(seed: int = 0, K: int = 7, per_reward: int = 9, n: int = 8, d_r: int = 2, size: int = 3):
    gen = torch.Generator().manual_seed(seed)
    train = random_pairs(K * per_reward, size, gen, scale=0.3)
    params = torch.rand(K, d_r, generator=gen, dtype=torch.float64) * 2 - 1
    index = torch.arange(K).repeat_interleave(per_reward)
    expert = random_pairs(n, size, gen, scale=0.3)
    expert[2] = expert[1]  # an identical pair
    expert[3, :2] = expert[0, :2]  # another action at the same state
    rewards = torch.rand(5, d_r, generator=gen, dtype=torch.float64) * 2 - 1
    return expert, train, params, index, rewards


def build(train, params, index, **kwargs) -> CKDELikelihood:
    kwargs.setdefault("conditional", True)
    kwargs.setdefault("action_dims", 2)
    return CKDELikelihood.from_merged(merge_training_pairs(train, params, index), **kwargs)


def naive_conditional(expert, train, pair_rewards, rewards, h, h_r, metric="cosine", d_s=2) -> np.ndarray:
    """``[B, n]`` ``log sum_j K_s K_a K_r - log sum_j K_s K_r``, one reward, pair and training pair at a time."""
    out = np.empty((len(rewards), len(expert)))
    for b, R in enumerate(np.asarray(rewards, float)):
        for i, x in enumerate(np.asarray(expert, float)):
            num, den = [], []
            for xj, Rj in zip(np.asarray(train, float), np.asarray(pair_rewards, float)):
                if metric == "cosine":
                    d_r = 1.0 - R @ Rj / max(np.linalg.norm(R), 1e-12) / max(np.linalg.norm(Rj), 1e-12)
                else:
                    d_r = float(np.linalg.norm(R - Rj))
                log_r = -d_r**2 / (2 * h_r)
                log_s = -float(np.sum((x[:d_s] - xj[:d_s]) ** 2)) / (2 * h)
                log_a = -float(np.sum((x[d_s:] - xj[d_s:]) ** 2)) / (2 * h)
                num.append(log_s + log_a + log_r)
                den.append(log_s + log_r)
            out[b, i] = np.logaddexp.reduce(num) - np.logaddexp.reduce(den)
    return out


@pytest.mark.parametrize("metric", ["cosine", "euclidean"])
@pytest.mark.parametrize("seed", [0, 1])
def test_conditional_matches_naive_loop(metric: str, seed: int) -> None:
    expert, train, params, index, rewards = problem(seed)
    h, h_r = 0.4, 0.3
    lik = build(train, params, index, state_bandwidth=h, reward_bandwidth=h_r, reward_metric=metric)
    want = naive_conditional(expert, train, params[index], rewards, h, h_r, metric)
    got = lik.per_pair(expert, rewards).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lik(expert, rewards).numpy(), want.sum(1), rtol=0, atol=1e-11)
    for b in range(rewards.shape[0]):  # the one-reward fast path
        assert abs(float(lik(expert, rewards[b])) - want[b].sum()) < 1e-11
    assert lik.uncovered_states.shape[0] == 0


def test_conditional_differs_from_joint_and_is_a_probability() -> None:
    expert, train, params, index, rewards = problem(2)
    cond = build(train, params, index, state_bandwidth=0.4, reward_bandwidth=0.3)
    joint = build(train, params, index, state_bandwidth=0.4, reward_bandwidth=0.3, conditional=False)
    pc, pj = cond.per_pair(expert, rewards), joint.per_pair(expert, rewards)
    assert bool((pc <= 1e-12).all())  # K_a <= 1: the ratio is at most 1
    assert float((pc - pj).abs().max()) > 0.1


def test_conditional_gradient_equals_autograd() -> None:
    expert, train, params, index, rewards = problem(3)
    h, h_r = 0.4, 0.3
    lik = build(train, params, index, state_bandwidth=h, reward_bandwidth=h_r)
    lik.set_expert(expert)
    # the reference: the same formula in plain torch, differentiated by autograd
    R = rewards.clone().requires_grad_(True)
    pair_R = params[index]
    unit = R / R.norm(dim=1, keepdim=True)
    log_r = -((1 - unit @ (pair_R / pair_R.norm(dim=1, keepdim=True)).T) ** 2) / (2 * h_r)  # [B, m]
    log_s = -((expert[:, None, :2] - train[None, :, :2]) ** 2).sum(-1) / (2 * h)  # [n, m]
    log_a = -((expert[:, None, 2:] - train[None, :, 2:]) ** 2).sum(-1) / (2 * h)
    ref = (torch.logsumexp(log_r[:, None, :] + (log_s + log_a)[None], -1)
           - torch.logsumexp(log_r[:, None, :] + log_s[None], -1)).sum(1)
    (want,) = torch.autograd.grad(ref.sum(), R)
    for batch in (True, False):  # the batched closed form and the one-reward fast path
        R2 = rewards.clone().requires_grad_(True)
        if batch:
            out = lik(None, R2)
            (got,) = torch.autograd.grad(out.sum(), R2)
        else:
            got = torch.stack([torch.autograd.grad(lik(None, r), r)[0]
                               for r in (R2[b].detach().clone().requires_grad_(True) for b in range(len(R2)))])
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-10)
    # the general path (chunked, autograd) and second derivatives
    lik.memory_budget_bytes = 2048
    R3 = rewards.clone().requires_grad_(True)
    (got,) = torch.autograd.grad(lik(None, R3).sum(), R3)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-10)


def test_conditional_hessian_is_finite_and_matches_finite_differences() -> None:
    expert, train, params, index, rewards = problem(4)
    lik = build(train, params, index, state_bandwidth=0.4, reward_bandwidth=0.3)
    lik.set_expert(expert)
    r0 = rewards[0]
    H = torch.autograd.functional.hessian(lambda r: lik(None, r), r0)
    eps = 1e-5
    fd = torch.stack([(torch.autograd.functional.jacobian(lambda r: lik(None, r), r0 + eps * e)
                       - torch.autograd.functional.jacobian(lambda r: lik(None, r), r0 - eps * e)) / (2 * eps)
                      for e in torch.eye(2, dtype=torch.float64)])
    torch.testing.assert_close(H, fd, rtol=1e-4, atol=1e-5)


def test_float32_agrees_with_float64() -> None:
    expert, train, params, index, rewards = problem(5)
    lik = build(train, params, index, state_bandwidth=0.4, reward_bandwidth=0.3)
    want = lik(expert, rewards)
    lik32 = lik.to(torch.float32)
    got = lik32(expert.float(), rewards.float())
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), want, rtol=1e-4, atol=1e-4)


def test_fallback_fires_where_no_training_pair_is_near() -> None:
    expert, train, params, index, rewards = problem(6)
    h = 0.05
    lik = build(train, params, index, state_bandwidth=h, reward_bandwidth=0.3)
    far = expert.clone()
    far[:3, :2] = torch.tensor([50.0, -40.0], dtype=torch.float64)  # no training state within sqrt(36 h)
    out = lik.per_pair(far, rewards)
    assert bool(torch.isfinite(out).all())
    assert lik.uncovered_states.shape[0] == 1
    # the fallback: log of the training pairs' marginal action density under K_a, the same for every reward
    log_a = -((far[:3, None, 2:] - train[None, :, 2:]) ** 2).sum(-1) / (2 * h)  # [3, m]
    want = torch.logsumexp(log_a, 1) - math.log(train.shape[0])
    torch.testing.assert_close(out[:, :3], want.expand(rewards.shape[0], 3), rtol=0, atol=1e-12)
    # a discrete action encoding with a narrow kernel: the training set's action frequency
    freq = (train[:, 2:] == far[0, 2:]).all(1).double().mean()
    assert abs(float(out[0, 0]) - math.log(float(freq))) < 2e-4  # other moves leak e^-10 each
    # no gradient through the fallback pairs; the rest are the covered ratio
    r = rewards[0].clone().requires_grad_(True)
    g_far = torch.autograd.grad(lik.per_pair(far[:3], r).sum(), r)[0]
    assert float(g_far.abs().max()) < 1e-12  # rounding of the constant rows only
    covered = lik.per_pair(expert[3:], rewards)
    lik.set_expert(far)
    torch.testing.assert_close(lik.per_pair(None, rewards)[:, 3:], covered, rtol=0, atol=1e-12)
    # the threshold is the documented one: just inside it the ratio is used
    assert UNCOVERED_LOG_KERNEL == -18.0


def test_conditional_needs_action_dims_and_validates_it() -> None:
    _, train, params, index, _ = problem()
    merged = merge_training_pairs(train, params, index)
    with pytest.raises(ValueError, match="action_dims"):
        CKDELikelihood.from_merged(merged, conditional=True)
    with pytest.raises(ValueError, match="action_dims"):
        CKDELikelihood.from_merged(merged, conditional=True, action_dims=4)
    with pytest.raises(ValueError, match="conditional"):
        CKDELikelihood.from_merged(merged, conditional="yes", action_dims=2)


@settings(max_examples=25, deadline=None)
@given(action_dims=st.integers(-3, 8), conditional=st.booleans())
def test_action_dims_boundary(action_dims: int, conditional: bool) -> None:
    _, train, params, index, rewards = problem()
    merged = merge_training_pairs(train, params, index)
    if 1 <= action_dims <= 3:
        lik = CKDELikelihood.from_merged(merged, conditional=conditional, action_dims=action_dims)
        assert bool(torch.isfinite(lik(train[:5], rewards)).all())
    else:
        with pytest.raises(ValueError, match="action_dims"):
            CKDELikelihood.from_merged(merged, conditional=conditional, action_dims=action_dims)


def test_file_round_trip_and_old_files_load_as_joint(tmp_path) -> None:
    expert, train, params, index, rewards = problem(7)
    lik = build(train, params, index, state_bandwidth=0.4, reward_bandwidth=0.3)
    lik.set_expert(expert)
    path = tmp_path / "lik.safetensors"
    lik.save(path)
    back = CKDELikelihood.load(path)
    assert back.conditional and back.action_dims == 2
    torch.testing.assert_close(back(None, rewards), lik(None, rewards), rtol=0, atol=0)
    # a version-1 file (before the conditional density): no conditional keys, loads as the joint
    joint = build(train, params, index, state_bandwidth=0.4, reward_bandwidth=0.3, conditional=False)
    joint.set_expert(expert)
    joint.save(path)
    tensors, meta = io.load_tensors(path, kind=FORMAT_KIND, version=FORMAT_VERSION)
    old_meta = {k: v for k, v in meta.items() if k not in ("conditional", "action_dims")}
    io.save_tensors(path, tensors, kind=FORMAT_KIND, metadata=old_meta, version=1)
    old = CKDELikelihood.load(path)
    assert not old.conditional and old.action_dims is None
    torch.testing.assert_close(old(None, rewards), joint(None, rewards), rtol=0, atol=0)
    assert FORMAT_VERSION == 2


def test_state_dict_round_trip_keeps_the_conditional_cache() -> None:
    expert, train, params, index, rewards = problem(8)
    lik = build(train, params, index, state_bandwidth=0.4, reward_bandwidth=0.3)
    lik.set_expert(expert)
    other = build(train[:20], params, index[:20], state_bandwidth=0.4, reward_bandwidth=0.3)
    other.load_state_dict(lik.state_dict())
    torch.testing.assert_close(other(None, rewards), lik(None, rewards), rtol=0, atol=1e-12)


def test_from_training_set_knows_the_action_columns() -> None:
    from kdbirl import LinearReward
    from kdbirl.demos import training_set
    from kdbirl.envs import gridworld_model

    model = gridworld_model(4)
    ts = training_set(model, LinearReward(model), 10, 80, horizon=8, seed=0, show_progress=False)
    for encoding, d_a in (("coords_move", 2), ("onehot", model.n_actions)):
        lik = CKDELikelihood.from_training_set(ts, encoding=encoding, conditional=True)
        assert lik.action_dims == d_a == lik.input_dim - (16 if encoding == "onehot" else 2)


def _direction_interval(theta: torch.Tensor, weights: torch.Tensor, level: float = 0.9) -> tuple[float, float]:
    """Central ``level`` interval of ``atan2(b2, b1)`` in degrees (the posterior here lies within (-90, 180))."""
    ang = torch.rad2deg(torch.atan2(theta[:, 1], theta[:, 0]))
    ang = torch.where(ang < -90.0, ang + 360.0, ang)
    order = torch.argsort(ang)
    cdf = torch.cumsum(weights[order] / weights.sum(), 0)
    pick = [min(int(torch.searchsorted(cdf, torch.tensor(q, dtype=cdf.dtype))), len(order) - 1)
            for q in ((1 - level) / 2, (1 + level) / 2)]
    return float(ang[order][pick[0]]), float(ang[order][pick[1]])


@pytest.mark.slow
def test_issue27_seed0_right_wall_expert_is_covered_by_the_conditional_posterior() -> None:
    """Issue 27's seed 0: on 32 x 32 the expert starts at the right wall and moves up 30 times.
    Every direction in (0, 135) degrees explains that; the joint CKDE's posterior is confident
    and wrong (training agents pointing right end up at the right wall), the conditional one
    holds the truth's 63.4 degrees in its 90 % interval. Since the calibration's truths are
    independent of the training set (24 Dec), the joint's tempered interval reaches the truth at
    its upper end (-12 to 63.4 degrees), but its mean stays about 35 degrees off (28 degrees)."""
    from kdbirl import LinearReward, expert_demonstrations
    from kdbirl.envs import gridworld_model
    from kdbirl.pipeline import KDBIRL

    model = gridworld_model(32)
    family = LinearReward(model)
    beta = torch.tensor([0.5, 1.0], dtype=torch.float64)
    expert = expert_demonstrations(model, family.rewards(beta), 30, horizon=64, seed=0)
    assert bool((expert.states // 32 == 31).all()) and len(set(expert.actions.tolist())) == 1
    truth = math.degrees(math.atan2(1.0, 0.5))
    intervals, means = {}, {}
    for likelihood in ("joint", "conditional"):
        kd = KDBIRL(model, family, horizon=64, likelihood=likelihood, inference="grid")
        post = kd.fit(expert, seed=0, show_progress=False)
        intervals[likelihood] = _direction_interval(post.param_samples, post.weights)
        ang = torch.rad2deg(torch.atan2(post.param_samples[:, 1], post.param_samples[:, 0]))
        means[likelihood] = float((post.weights / post.weights.sum() * ang).sum())
    lo, hi = intervals["conditional"]
    assert lo <= truth <= hi and hi - lo > 20.0, intervals
    assert abs(means["conditional"] - truth) < 10.0, means
    assert abs(means["joint"] - truth) > 25.0, means  # the failure the conditional density removes
    assert intervals["joint"][1] <= truth + 1e-9, intervals  # at most reaching the truth at its edge


def test_simulated_experts_follow_the_real_trajectory_structure() -> None:
    from kdbirl import LinearReward
    from kdbirl.envs import gridworld_model
    from kdbirl.demos import Trajectories
    from kdbirl.likelihood.tempering import simulate_experts, trajectory_structure

    model = gridworld_model(5)
    family = LinearReward(model)
    rewards = family.rewards(family.sample_prior(3, generator=torch.Generator().manual_seed(0)))
    gen = torch.Generator().manual_seed(1)
    pairs, owner = simulate_experts(model, rewards, 12, horizon=8, agent="optimal", alpha=1.0, generator=gen,
                                    trajectory_lengths=(7, 3, 2))
    assert len(pairs) == 36 and owner.tolist() == [0] * 12 + [1] * 12 + [2] * 12
    per_set = [torch.unique_consecutive(pairs.trajectory_ids[owner == j], return_counts=True)[1].tolist()
               for j in range(3)]
    assert per_set == [[7, 3, 2]] * 3
    # each trajectory is contiguous in time: next_state of step t is the state of step t + 1
    first = pairs.subset(slice(0, 7))
    assert bool((first.next_states[:-1] == first.states[1:]).all())
    # the real data's structure; None for the default protocol (ceil(n / horizon) trajectories of horizon)
    default = Trajectories(torch.zeros(2, 9, dtype=torch.long), torch.zeros(2, 8, dtype=torch.long)).to_pairs()
    assert trajectory_structure(default.subset(slice(0, 12)), 8) is None
    assert trajectory_structure(default.subset(slice(0, 12)), 5) == (8, 4)
    with pytest.raises(ValueError, match="trajectory_lengths"):
        simulate_experts(model, rewards, 12, horizon=8, agent="optimal", alpha=1.0, generator=gen,
                         trajectory_lengths=(7, 3))


def test_calibration_counts_each_trajectorys_distinct_pairs_once() -> None:
    from kdbirl import LinearReward
    from kdbirl.demos import training_set
    from kdbirl.envs import gridworld_model
    from kdbirl.likelihood.tempering import calibrate_tempering

    model = gridworld_model(4)
    family = LinearReward(model)
    ts = training_set(model, family, 20, 200, horizon=8, seed=0, show_progress=False)
    lik = CKDELikelihood.from_training_set(ts, conditional=True)
    common = dict(expert_pairs=16, horizon=16, simulations=20, design_points=64, seed=3)
    count = calibrate_tempering(lik, model, family, **common)
    once = calibrate_tempering(lik, model, family, repeats="once", **common)
    # optimal agents on 4 x 4 reach their corner within 6 steps and repeat one pair there: fewer factors
    assert once.tau != count.tau or once.coverage_error != count.coverage_error
    with pytest.raises(ValueError, match="repeats"):
        calibrate_tempering(lik, model, family, repeats="twice", **common)


def test_conditional_on_continuous_observations_prefers_the_true_reward():
    """MountainCar: (observation, action) inputs, the action the last column; the conditional CKDE
    through KDBIRL's control-task path."""
    from kdbirl.envs.mountaincar import MountainCar
    from kdbirl.pipeline import KDBIRL
    from kdbirl.rewards import make_reward_family

    car = MountainCar({"bins": [15, 15], "bias": True, "quadrature": 5})
    family = make_reward_family("features", car.model())
    truth = torch.tensor([0.0, 0.0, 0.0, 0.0, -1.0], dtype=torch.float64)
    demos = car.agent_demonstrations(family.rewards(truth), n_trajectories=3, seed=0)
    kd = KDBIRL(car.model(), family, training_rewards=60, training_pairs=3000, horizon=car.horizon,
                simulator=car.task, inference="svi", calibration="none", state_bandwidth=0.002,
                likelihood="conditional")
    lik = kd.fit_likelihood(seed=0, show_progress=False)
    assert lik.conditional and lik.action_dims == 1 and lik.input_dim == 3
    lik.set_expert(car.task.encode(demos.observations, demos.actions))
    pp = lik.per_pair(None, torch.stack([truth, -truth]))
    assert bool(torch.isfinite(pp).all()) and bool((pp <= 1e-12).all())
    assert float(pp[0].sum()) > float(pp[1].sum()) + 100.0  # measured: -67 against -455 (training seed 0)


def test_kdbirl_calibrates_with_the_experts_trajectory_structure() -> None:
    """Three short trajectories instead of the default protocol's one: the calibration simulates
    three, and the power is not cached under n (which means the default structure)."""
    from kdbirl import LinearReward
    from kdbirl.demos import rollout, agent_policy
    from kdbirl.envs import gridworld_model
    from kdbirl.likelihood.tempering import trajectory_structure
    from kdbirl.pipeline import KDBIRL

    model = gridworld_model(4)
    family = LinearReward(model)
    reward = family.rewards(torch.tensor([-1.0, 1.0], dtype=torch.float64))
    trajs, _ = rollout(model, agent_policy(model, reward[None]), 3, 6, seed=0)
    expert = trajs.to_pairs()
    assert trajectory_structure(expert, 8) == (6, 6, 6)
    kd = KDBIRL(model, family, horizon=8, inference="grid", grid_resolution=21, calibration_sims=20,
                calibration_points=64, likelihood="conditional")
    post = kd.fit(expert, seed=0, show_progress=False)
    assert post.diagnostics["likelihood"] == "conditional" and 0.0 < kd.tau <= 10.0
    assert 18 not in kd.likelihood.tempering
    same = KDBIRL(model, family, horizon=8, inference="grid", grid_resolution=21, calibration_sims=20,
                  calibration_points=64, likelihood="conditional")
    same.fit_likelihood(seed=0, show_progress=False)
    assert same.calibrate(18, seed=0, trajectory_lengths=(6, 6, 6)).tau == kd.tau
    same.calibrate(18, seed=0)  # the default structure: cached under n
    assert 18 in same.likelihood.tempering


@settings(max_examples=30, deadline=None)
@given(lengths=st.lists(st.integers(-2, 6), min_size=0, max_size=4), n=st.integers(1, 10))
def test_trajectory_lengths_boundary(lengths: list[int], n: int) -> None:
    from kdbirl import LinearReward
    from kdbirl.envs import gridworld_model
    from kdbirl.likelihood.tempering import simulate_experts

    model = gridworld_model(3)
    rewards = LinearReward(model).rewards(torch.tensor([[1.0, 0.5], [-0.5, 1.0]], dtype=torch.float64))
    gen = torch.Generator().manual_seed(0)
    if lengths and min(lengths) >= 1 and sum(lengths) == n:
        pairs, owner = simulate_experts(model, rewards, n, horizon=4, agent="optimal", alpha=1.0, generator=gen,
                                        trajectory_lengths=tuple(lengths))
        assert len(pairs) == 2 * n and owner.tolist() == [0] * n + [1] * n
        assert torch.unique_consecutive(pairs.trajectory_ids, return_counts=True)[1].tolist() == lengths * 2
    else:
        with pytest.raises(ValueError, match="trajectory_lengths"):
            simulate_experts(model, rewards, n, horizon=4, agent="optimal", alpha=1.0, generator=gen,
                             trajectory_lengths=tuple(lengths))
