"""Leave-one-out for the state-conditional CKDE (issue 27): ``set_expert(x, leave_out=...)`` with
``conditional=True`` scores each pair as the conditional CKDE refitted without that agent, coverage
test and action prior included, so the tempering calibration can take the training agents as truths."""
from __future__ import annotations

import math

import pytest
import torch

from kdbirl.likelihood import CKDELikelihood, merge_training_pairs

MOVES = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=torch.float64)
FAR = torch.tensor([14.0, -9.0])  # a state only agent 0 visits, far from every other training input
ZED = torch.tensor([-7.0, 3.0])  # a state agents 2 and 3 alone visit


def shared_problem(seed: int, K: int = 6, per: int = 14, size: int = 6):
    """Training pairs on a size x size lattice where agents share cells and pairs; agent 0 alone visits
    ``FAR`` and alone takes the move (0, 0) there; agents 2 and 3 alone visit ``ZED``. Expert pairs:
    training pairs, new pairs, one at ``ZED`` and three at ``FAR`` (the last three)."""
    g = torch.Generator().manual_seed(seed)
    cells = torch.randint(0, size, (K * per, 2), generator=g).double()
    moves = MOVES[torch.randint(1, 5, (K * per,), generator=g)]
    train = torch.cat([cells, moves], 1)
    train[per:2 * per] = train[:per]  # agent 1 repeats agent 0's pairs (shared inputs across agents)
    train[per - 2] = torch.cat([FAR, MOVES[0]])  # agent 0's own state and action
    train[per - 1] = torch.cat([FAR, MOVES[1]])
    train[2 * per] = torch.cat([ZED, MOVES[1]])  # agents 2 and 3 alone visit ZED, taking opposite moves
    train[3 * per] = torch.cat([ZED, MOVES[2]])
    params = torch.rand(K, 3, generator=g, dtype=torch.float64) * 2 - 1
    index = torch.arange(K).repeat_interleave(per)
    fresh = torch.cat([torch.randint(0, size, (6, 2), generator=g).double(),
                       MOVES[torch.randint(0, 5, (6,), generator=g)]], 1)
    far = torch.stack([torch.cat([FAR, MOVES[0]]), torch.cat([FAR, MOVES[2]]), torch.cat([FAR + 0.2, MOVES[1]])])
    expert = torch.cat([train[::5], fresh, torch.cat([ZED, MOVES[1]])[None], far])
    return train, params, index, expert


def fit(train, params, index, **kwargs) -> CKDELikelihood:
    kwargs.setdefault("state_bandwidth", 0.5)
    kwargs.setdefault("reward_bandwidth", 0.3)
    return CKDELikelihood.from_merged(merge_training_pairs(train, params, index), conditional=True, action_dims=2,
                                      **kwargs)


def column_agent(lik: CKDELikelihood, params: torch.Tensor, k: int) -> int:
    """The agent whose reward is row ``k`` of ``lik.training_rewards`` (sorted), -1 for -1."""
    return -1 if k < 0 else int(torch.nonzero((params == lik.training_rewards[k]).all(1)).reshape(-1)[0])


def check_against_refits(train, params, index, expert, leave, rewards, **kwargs) -> CKDELikelihood:
    lik = fit(train, params, index, **kwargs)
    lik.set_expert(expert, leave_out=leave)
    per_pair = lik.per_pair(None, rewards)
    assert torch.isfinite(per_pair).all()
    seen = 0
    for k in range(-1, lik.num_training_rewards):
        at = leave == k
        if not at.any():
            continue
        keep = index != column_agent(lik, params, k)
        refit = fit(train[keep], params, index[keep], **kwargs)
        torch.testing.assert_close(per_pair[:, at], refit.per_pair(expert[at], rewards), rtol=1e-12, atol=1e-10)
        seen += 1
    assert seen == int(torch.unique(leave).numel())
    torch.testing.assert_close(lik(None, rewards), per_pair.sum(1), rtol=1e-12, atol=1e-9)
    return lik


@pytest.mark.parametrize("metric, h", [("cosine", 0.5), ("euclidean", 0.5), ("cosine", 0.03)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_agent_left_out_equals_its_refit(metric, h, seed):
    """Every pair leaves out one agent k (each k in turn): it scores the CKDE refitted without k."""
    train, params, index, expert = shared_problem(seed)
    rewards = torch.rand(30, 3, generator=torch.Generator().manual_seed(seed + 50), dtype=torch.float64) * 2 - 1
    for k in range(params.shape[0]):
        leave = torch.full((expert.shape[0],), k)
        check_against_refits(train, params, index, expert, leave, rewards, reward_metric=metric, state_bandwidth=h)


@pytest.mark.parametrize("metric", ["cosine", "euclidean"])
def test_mixed_leave_out_with_the_fallback_of_a_state_only_the_left_out_agent_covers(metric):
    train, params, index, expert = shared_problem(3)
    g = torch.Generator().manual_seed(4)
    leave = torch.randint(-1, 6, (expert.shape[0],), generator=g)
    x = torch.cat([expert, expert[-3:], expert[:4]])  # FAR's pairs again under other agents, some pairs twice
    probe = fit(train, params, index, reward_metric=metric)
    agent0 = int(torch.nonzero((probe.training_rewards == params[0]).all(1)).reshape(-1)[0])  # agent 0's column
    leave[-3:] = (agent0 + 1) % 6  # FAR's pairs once with agent 0 kept...
    leave = torch.cat([leave, torch.tensor([agent0, agent0, -1]), (leave[:4] + 1) % 6])
    rewards = torch.rand(25, 3, generator=g, dtype=torch.float64) * 2 - 1
    lik = check_against_refits(train, params, index, x, leave, rewards, reward_metric=metric)
    # ...and once without it: FAR is uncovered there, its pairs score the refit's action prior
    far = (x[:, :2] - FAR).norm(dim=1) < 1.0
    without = far & (leave == agent0)
    assert without.sum() == 2 and lik.uncovered_states.shape[0] >= 1
    keep = index != 0
    refit = fit(train[keep], params, index[keep], reward_metric=metric)
    prior = refit.action_log_prior(x[without][:, 2:])
    torch.testing.assert_close(lik.per_pair(None, rewards)[:, without], prior.expand(25, -1), rtol=0, atol=1e-12)
    # the move (0, 0) only agent 0 took is rarer without it than in the full fit's prior
    assert float(prior[0]) < float(fit(train, params, index).action_log_prior(x[without][:1, 2:])[0])
    # with agent 0 kept, FAR is covered: its pairs are kernel ratios over agent 0's pairs there, not a prior
    kept = far & (leave != agent0)
    full_prior = fit(train, params, index, reward_metric=metric).action_log_prior(x[kept][:, 2:])
    assert kept.sum() == 4
    assert bool(((lik.per_pair(None, rewards)[:, kept] - full_prior).abs() > 0.05).all())


def test_all_minus_one_is_the_plain_cache():
    train, params, index, expert = shared_problem(5)
    rewards = torch.rand(20, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64) * 2 - 1
    lik, plain = fit(train, params, index), fit(train, params, index)
    lik.set_expert(expert, leave_out=torch.full((expert.shape[0],), -1))
    plain.set_expert(expert)
    torch.testing.assert_close(lik.per_pair(None, rewards), plain.per_pair(None, rewards), rtol=0, atol=1e-12)
    assert torch.equal(lik.uncovered_states, plain.uncovered_states)


def test_rows_the_pruning_emptied_are_recomputed_for_the_refit():
    """At h = 0.002 an opposite move at the same cell is 1000 log units below the pair's own: at ZED
    the full fit's pruned row keeps only agent 2's entry (its move); with agent 2 left out, the refit
    keeps agent 3's, and so must the leave-out cache's (recomputed) row."""
    train, params, index, expert = shared_problem(0)
    h = 0.002
    plain = fit(train, params, index, state_bandwidth=h)
    assert plain._prunes_state_kernel(torch.zeros(1, 2), plain.pair_counts.double())
    plain.set_expert(expert)
    assert not torch.isfinite(plain.expert_log_kernel).all()  # the pruning dropped entries
    rewards = torch.rand(20, 3, generator=torch.Generator().manual_seed(8), dtype=torch.float64) * 2 - 1
    for k in range(params.shape[0]):
        leave = torch.full((expert.shape[0],), k)
        lik = check_against_refits(train, params, index, expert, leave, rewards, state_bandwidth=h)
        assert torch.isfinite(lik.per_pair(None, rewards)).all()


@pytest.mark.parametrize("kind", ["mixed", "every"])
def test_set_log_likelihoods_on_the_leave_out_cache_equal_the_per_pair_sums(kind):
    import scipy.sparse as sp

    train, params, index, expert = shared_problem(9)
    g = torch.Generator().manual_seed(10)
    leave = torch.randint(-1, 6, (expert.shape[0],), generator=g) if kind == "mixed" else \
        torch.arange(expert.shape[0]) % 6
    lik = fit(train, params, index)
    lik.set_expert(expert, leave_out=leave)
    counts = (torch.rand(9, expert.shape[0], generator=g) < 0.4).double() * torch.randint(
        1, 4, (9, expert.shape[0]), generator=g).double()
    rewards = torch.rand(40, 3, generator=g, dtype=torch.float64) * 2 - 1
    folded = lik.set_log_likelihoods(rewards, sp.csr_matrix(counts.numpy()))
    torch.testing.assert_close(folded, lik.per_pair(None, rewards) @ counts.T, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- the calibration


def conditional_kdbirl(seed: int = 0):
    from kdbirl.envs import gridworld_model
    from kdbirl.pipeline import KDBIRL
    from kdbirl.rewards import LinearReward

    model = gridworld_model(6)
    kd = KDBIRL(model, LinearReward(model), horizon=8, inference="grid", training_rewards=30, training_pairs=600,
                likelihood="conditional")
    kd.fit_likelihood(seed=seed, show_progress=False)
    return kd


# the training agents as truths, each scored by the refit without it: tests/test_calibration_cost.py
# (test_training_truths_leave_each_agent_out_and_solve_only_the_rest, both densities)


def test_where_the_agents_cannot_serve_the_conditional_calibration_is_unchanged(monkeypatch):
    """n = 25 > the agents' 20 pairs: no agent serves, and tau is the fresh-truth calibration's of
    before this change (training_simulations refusing the conditional likelihood)."""
    import kdbirl.likelihood.tempering as tempering

    kd = conditional_kdbirl(2)
    options = dict(expert_pairs=25, horizon=8, simulations=40, design_points=128, seed=5, training=kd.training_data)
    now = tempering.calibrate_tempering(kd.likelihood, kd.model, kd.family, **options)
    monkeypatch.setattr(tempering, "training_simulations", lambda *a: None)
    before = tempering.calibrate_tempering(kd.likelihood, kd.model, kd.family, **options)
    assert now.tau == before.tau and now.coverage_error == before.coverage_error


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_agents_as_truths_give_a_tau_near_the_fresh_truths(monkeypatch, seed):
    """6 x 6 grid, K = 30 agents, n = 12, J = 200, P = 1024: the agents as 30 of the 200 truths
    (leave-one-out) against 200 fresh truths. Measured: tau 0.178 / 0.178, 0.158 / 0.141,
    0.126 / 0.178 (seeds 0-2), within 0.15 decades (3 steps of TAU_GRID), as the +-20 % noise of
    J = 200 allows (``docs/calibration.md``)."""
    import kdbirl.likelihood.tempering as tempering

    kd = conditional_kdbirl(seed)
    options = dict(expert_pairs=12, horizon=8, simulations=200, design_points=1024, seed=seed,
                   training=kd.training_data)
    with_agents = tempering.calibrate_tempering(kd.likelihood, kd.model, kd.family, **options)
    monkeypatch.setattr(tempering, "training_simulations", lambda *a: None)
    fresh = tempering.calibrate_tempering(kd.likelihood, kd.model, kd.family, **options)
    assert abs(math.log10(with_agents.tau / fresh.tau)) <= 0.2


def test_conditional_leave_out_survives_a_state_bandwidth_change_and_float32():
    train, params, index, expert = shared_problem(11)
    leave = torch.arange(expert.shape[0]) % 7 - 1
    rewards = torch.rand(20, 3, generator=torch.Generator().manual_seed(12), dtype=torch.float64) * 2 - 1
    lik = fit(train, params, index)
    lik.set_expert(expert, leave_out=leave)
    lik.state_bandwidth = 0.2
    again = fit(train, params, index, state_bandwidth=0.2)
    again.set_expert(expert, leave_out=leave)
    torch.testing.assert_close(lik.per_pair(None, rewards), again.per_pair(None, rewards), rtol=0, atol=1e-12)
    single = fit(train, params, index, state_bandwidth=0.2, dtype=torch.float32)
    single.set_expert(expert, leave_out=leave)
    value = single.per_pair(None, rewards.float())
    assert value.dtype == torch.float32
    torch.testing.assert_close(value.double(), again.per_pair(None, rewards), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("setting, fresh_solves", [(None, 40), ("fresh", 40), ("training", 10)])
def test_kdbirl_calibration_truths_default_is_per_likelihood(monkeypatch, setting, fresh_solves):
    """The conditional density's default protocol is ``fresh`` (all J truths solved); ``training``
    lets its K = 30 agents serve (10 solved); the joint's default stays ``training``."""
    import kdbirl.likelihood.tempering as tempering
    from kdbirl.envs import gridworld_model
    from kdbirl.pipeline import KDBIRL
    from kdbirl.rewards import LinearReward

    model = gridworld_model(6)
    kw = {} if setting is None else {"calibration_truths": setting}
    kd = KDBIRL(model, LinearReward(model), horizon=8, inference="grid", training_rewards=30, training_pairs=600,
                likelihood="conditional", calibration_sims=40, calibration_points=256, **kw)
    kd.fit_likelihood(seed=2, show_progress=False)
    assert kd.calibration_truths == (setting or "fresh")
    solved = []
    policy = tempering.agent_policy
    monkeypatch.setattr(tempering, "agent_policy", lambda m, r, *a, **k: solved.append(r.shape[0]) or policy(m, r, *a, **k))
    kd.calibrate(12, seed=3)
    assert solved == [fresh_solves] and kd.tempering.simulations == 40
    joint = KDBIRL(model, LinearReward(model), horizon=8, inference="grid", training_rewards=30, training_pairs=600)
    assert joint.calibration_truths == "training"
