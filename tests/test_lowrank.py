"""Low-rank (Woodbury) evaluation and policy iteration near a reference (kdbirl/mdp/lowrank.py):
against dense solves, against the certified value iteration, and the posterior EVD before it."""
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kdbirl.envs import gridworld_model
from kdbirl.mdp import TabularMDP
from kdbirl.mdp.lowrank import ReferenceInverse, optimal_policies_near
from kdbirl.mdp.optimality import optimal_policies
from kdbirl.mdp.planning import greedy_policy, policy_evaluation, policy_transitions, value_iteration


def _dense_values(model: TabularMDP, policy: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
    """``[K, S]`` values by a dense solve of ``(I - gamma P_pi) V = R`` per policy."""
    P = policy_transitions(model, policy)
    eye = torch.eye(model.n_states, dtype=torch.float64)
    K = max(P.shape[0], rewards.shape[0])
    P, R = P.expand(K, -1, -1), rewards.expand(K, -1)
    return torch.stack([torch.linalg.solve(eye - model.gamma * P[k], R[k]) for k in range(K)])


def _random_mdp(S: int, A: int, gamma: float, seed: int, masked: bool = False) -> TabularMDP:
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(S, A, S, generator=gen, dtype=torch.float64)
    keep = torch.rand(S, A, S, generator=gen) < 0.3
    keep[torch.arange(S), :, torch.arange(S)] = True
    P = torch.where(keep, logits.exp(), torch.zeros((), dtype=torch.float64))
    coords = torch.stack([torch.arange(S, dtype=torch.float64), torch.zeros(S, dtype=torch.float64)], 1)
    mask = None
    if masked:
        mask = torch.rand(S, A, generator=gen) < 0.6
        mask[torch.arange(S), torch.randint(A, (S,), generator=gen)] = True
    return TabularMDP(P / P.sum(-1, keepdim=True), gamma, torch.full((S,), 1.0 / S), coords, coords.clone(),
                      action_mask=mask)


def _models():
    return [("slip gridworld", gridworld_model(6, slip=0.2, gamma=0.95)),
            ("slip gridworld, gamma 0.999", gridworld_model(5, slip=0.1, gamma=0.999)),
            ("random MDP", _random_mdp(40, 4, 0.9, seed=3)),
            ("random MDP, masked", _random_mdp(30, 5, 0.95, seed=4, masked=True))]


def _allowed_random_policy(model: TabularMDP, K: int, gen: torch.Generator) -> torch.Tensor:
    S, A = model.n_states, model.n_actions
    score = torch.rand(K, S, A, generator=gen)
    if model.action_mask is not None:
        score = score.masked_fill(~model.action_mask, -1.0)
    return score.argmax(-1)


def _flipped(model: TabularMDP, reference: torch.Tensor, share: float, gen: torch.Generator) -> torch.Tensor:
    """``reference`` with each state's action redrawn (allowed) with probability ``share``."""
    policy = reference.clone()
    flip = torch.rand(model.n_states, generator=gen) < share
    policy[flip] = _allowed_random_policy(model, 1, gen)[0][flip]
    return policy


def _first_allowed(model: TabularMDP) -> torch.Tensor:
    if model.action_mask is None:
        return torch.zeros(model.n_states, dtype=torch.long)
    return model.action_mask.to(torch.int8).argmax(-1)


@pytest.mark.parametrize("name, model", _models())
def test_woodbury_values_equal_the_dense_solve(name, model):
    gen = torch.Generator().manual_seed(0)
    S, A = model.n_states, model.n_actions
    reference = _allowed_random_policy(model, 1, gen)[0]
    inverse = ReferenceInverse.of(model, reference)
    R = torch.randn(6, S, generator=gen, dtype=torch.float64)
    near = reference.repeat(6, 1)
    for k in range(1, 6):  # from 2 changed states to every state
        changed = torch.randperm(S, generator=gen)[: [0, 2, 5, S // 3, S // 2, S][k]]
        near[k, changed] = _allowed_random_policy(model, 1, gen)[0][changed]
    ties = greedy_policy(value_iteration(model, R).q_values)  # uniform over ties: stochastic rows
    mixed = torch.softmax(torch.randn(6, S, A, generator=gen, dtype=torch.float64), -1)
    if model.action_mask is not None:
        mixed = mixed * model.action_mask
        mixed = mixed / mixed.sum(-1, keepdim=True)
    for policy in (near, ties, mixed):
        sol = inverse.evaluate(policy, R)
        assert (sol.values - _dense_values(model, policy, R)).abs().max() < 1e-8, name
        assert bool((sol.error_bound <= 1e-10).all() | sol.at_rounding.all()), name
    one = inverse.evaluate(near[3:4], R)  # one policy, many rewards
    assert (one.values - _dense_values(model, near[3:4].expand(6, S), R)).abs().max() < 1e-8
    many = inverse.evaluate(near, R[:1])  # many policies, one reward
    assert (many.values - _dense_values(model, near, R[:1])).abs().max() < 1e-8


@pytest.mark.parametrize("name, model", _models())
def test_policy_iteration_near_a_reference_gives_the_certified_sets(name, model):
    gen = torch.Generator().manual_seed(1)
    S = model.n_states
    mean = torch.randn(S, generator=gen, dtype=torch.float64)
    samples = mean + 0.3 * torch.randn(12, S, generator=gen, dtype=torch.float64)
    samples[3] = 0.0  # a constant reward: every action ties, with different rows
    samples[4] = samples[5]  # a repeat
    start = optimal_policies(model, mean[None]).first_action[0]
    truth = torch.randn(S, generator=gen, dtype=torch.float64)
    found = optimal_policies_near(model, samples, start, evaluate=truth)
    plain = optimal_policies(model, samples)
    assert torch.equal(found.sets.optimal_actions, plain.optimal_actions), name
    assert bool(found.sets.certified.all())
    assert (found.sets.values - value_iteration(model, samples, tol=1e-12).values).abs().max() < 1e-8
    # the policies it ends with are optimal, and their values under ``evaluate`` are exact
    assert bool(plain.optimal_actions.gather(2, found.policies[..., None]).all())
    assert (found.values - _dense_values(model, found.policies, truth[None])).abs().max() < 1e-8
    assert not bool(found.same_moves[3]) or model.n_actions == 1  # the constant reward's ties move apart
    same = found.same_moves
    dense_sets = _dense_values(model, found.sets.policy[same], truth[None])
    assert (found.values[same] - dense_sets).abs().max() < 1e-8


def test_posterior_evd_equals_the_certified_value_iteration_route(monkeypatch):
    """The posterior EVD through the low-rank route equals the one before it (to 1e-8), on
    posteriors concentrated and spread, weighted and not."""
    import kdbirl.metrics.policy as policy_metrics
    from kdbirl.metrics import evd, normalized_evd, posterior_evd

    for make in (lambda: _random_mdp(40, 4, 0.9, seed=5), lambda: _random_mdp(30, 5, 0.95, seed=6, masked=True),
                 lambda: gridworld_model(5, slip=0.2, gamma=0.95)):
        gen = torch.Generator().manual_seed(2)
        S = make().n_states
        truth = torch.randn(S, generator=gen, dtype=torch.float64)
        for spread, weighted in ((0.05, False), (0.5, True), (2.0, False)):
            samples = truth + spread * torch.randn(60, S, generator=gen, dtype=torch.float64)
            weights = torch.rand(60, generator=gen, dtype=torch.float64) if weighted else None
            values = {}
            for near in (True, False):
                monkeypatch.setattr(policy_metrics, "_near_route", lambda m, near=near: near)
                fresh = make()  # no caches from the other route
                values[near] = (posterior_evd(fresh, truth, samples, weights, max_samples=40),
                                evd(fresh, truth, samples.mean(0)), normalized_evd(fresh, truth, samples.mean(0)))
            for a, b in zip(values[True], values[False]):
                assert abs(a - b) < 1e-8, (S, spread)


@pytest.mark.parametrize("name, model", _models())
def test_a_derived_inverse_equals_a_fresh_one(name, model):
    """A reference near a factored one gets its inverse by a Woodbury step from it: the same ``G``
    (to 1e-10 of its size) and the same certified values as a fresh factorisation."""
    from kdbirl.mdp.lowrank import DERIVE_SHARE

    gen = torch.Generator().manual_seed(5)
    S = model.n_states
    base_policy = _allowed_random_policy(model, 1, gen)[0]
    R = torch.randn(3, S, generator=gen, dtype=torch.float64)
    for changed in (1, max(1, int(DERIVE_SHARE * S)), S):
        near = base_policy.clone()
        where = torch.randperm(S, generator=gen)[:changed]
        near[where] = _allowed_random_policy(model, 1, gen)[0][where]
        base = ReferenceInverse(model, base_policy)
        derived = ReferenceInverse(model, near, base)
        fresh = ReferenceInverse(model, near)
        assert derived.derived and not fresh.derived
        scale = float(fresh._t.G.abs().max())
        assert (derived._t.G - fresh._t.G).abs().max() <= 1e-10 * scale, (name, changed)
        policies = _allowed_random_policy(model, 4, gen)
        policies[0] = near
        sol = derived.evaluate(policies, R[:1])
        assert (sol.values - _dense_values(model, policies, R[:1])).abs().max() < 1e-8, (name, changed)


def test_of_derives_near_a_factored_reference_and_keeps_it():
    """``of`` derives a reference within DERIVE_SHARE of a cached factored one, factors a far one
    afresh, never derives from a derived one, and keeps the last factored one beside the last two."""
    from kdbirl.mdp.lowrank import DERIVE_SHARE

    model = _random_mdp(40, 4, 0.9, seed=8)
    gen = torch.Generator().manual_seed(6)
    S = model.n_states
    truth = _allowed_random_policy(model, 1, gen)[0]
    first = ReferenceInverse.of(model, truth)
    assert not first.derived

    def moved(policy, k):
        out = policy.clone()
        out[:k] = (out[:k] + 1) % model.n_actions
        return out
    within = int(DERIVE_SHARE * S)
    a = ReferenceInverse.of(model, moved(truth, within))
    assert a.derived and model._reference_inverses == [first, a]
    far = ReferenceInverse.of(model, moved(truth, within + 1))
    assert not far.derived  # one state beyond the share: factored afresh
    assert model._reference_inverses == [a, far]
    b = ReferenceInverse.of(model, moved(far.reference, 3))  # near the new factored one
    c = ReferenceInverse.of(model, moved(b.reference, 2))  # near b, which is derived: from ``far``
    assert b.derived and c.derived
    assert model._reference_inverses == [far, b, c]  # the last two, and the last factored one
    assert ReferenceInverse.of(model, c.reference) is c
    fresh = ReferenceInverse(model, c.reference)
    assert (c._t.G - fresh._t.G).abs().max() <= 1e-10 * float(fresh._t.G.abs().max())


def test_the_harness_truth_reference_leaves_the_posterior_evd_unchanged():
    """The harness factors the truth's policy first (``truth_returns``) and each method's mean is
    derived from it: the posterior EVD and nEVD equal those without it to 1e-9."""
    from kdbirl.metrics import normalized_evd, posterior_evd, truth_returns

    make = lambda: _random_mdp(50, 4, 0.9, seed=9)  # noqa: E731
    gen = torch.Generator().manual_seed(3)
    S = make().n_states
    truth = torch.randn(S, generator=gen, dtype=torch.float64)
    for spread in (0.05, 0.3, 3.0):
        samples = truth + spread * torch.randn(50, S, generator=gen, dtype=torch.float64)
        plain, shared = make(), make()
        truth_returns(shared, truth)
        assert len(shared._reference_inverses) == 1
        a = (posterior_evd(plain, truth, samples), normalized_evd(plain, truth, samples.mean(0)))
        b = (posterior_evd(shared, truth, samples), normalized_evd(shared, truth, samples.mean(0)))
        assert abs(a[0] - b[0]) < 1e-9 and abs(a[1] - b[1]) < 1e-9, spread


def test_bad_inputs_are_named():
    model = _random_mdp(10, 3, 0.9, seed=7, masked=True)
    S, A = model.n_states, model.n_actions
    with pytest.raises(ValueError, match=r"^reference: got shape \(9,\)"):
        ReferenceInverse(model, torch.zeros(9, dtype=torch.long))
    with pytest.raises(ValueError, match=r"^reference: got shape .* dtype torch.float64"):
        ReferenceInverse(model, torch.zeros(S, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"^reference: got actions outside \[0, 3\)"):
        ReferenceInverse(model, torch.full((S,), 3))
    bad = _first_allowed(model).clone()
    s = int(torch.nonzero(~model.action_mask.all(-1))[0])
    bad[s] = int(torch.nonzero(~model.action_mask[s])[0])
    with pytest.raises(ValueError, match="^reference: takes a masked action"):
        ReferenceInverse(model, bad)
    inverse = ReferenceInverse.of(model, _first_allowed(model))
    R = torch.zeros(2, S, dtype=torch.float64)
    with pytest.raises(ValueError, match="^policies: take a masked action"):
        inverse.evaluate(bad[None], R)
    with pytest.raises(ValueError, match="^policies: got shape"):
        inverse.evaluate(torch.zeros(2, S + 1, dtype=torch.long), R)
    with pytest.raises(ValueError, match="^policies: contains NaN"):
        inverse.evaluate(torch.full((1, S, A), float("nan"), dtype=torch.float64), R)
    with pytest.raises(ValueError, match="^policies: rows must be probability distributions"):
        inverse.evaluate(torch.full((1, S, A), 0.5, dtype=torch.float64), R)
    with pytest.raises(ValueError, match="^rewards: got 2 rewards for 3 policies"):
        inverse.evaluate(_first_allowed(model).repeat(3, 1), R)
    with pytest.raises(ValueError, match="^tol: "):
        inverse.evaluate(_first_allowed(model)[None], R, tol=0.0)
    with pytest.raises(ValueError, match="^evaluate: got shape"):
        optimal_policies_near(model, R, _first_allowed(model), evaluate=R)
    with pytest.raises(ValueError, match="^first_check: "):
        optimal_policies(model, R, first_check=1)
    big = gridworld_model(46, slip=0.1, gamma=0.9)  # 2116 states: beyond the dense tables
    with pytest.raises(ValueError, match="^model: has 2116 states"):
        ReferenceInverse(big, torch.zeros(big.n_states, dtype=torch.long))


@settings(max_examples=40)
@given(S=st.integers(2, 12), A=st.integers(1, 4), gamma=st.floats(0.05, 0.99), seed=st.integers(0, 2**16),
       changed=st.floats(0.0, 1.0), masked=st.booleans(), stochastic=st.booleans())
def test_property_woodbury_equals_dense(S, A, gamma, seed, changed, masked, stochastic):
    model = _random_mdp(S, A, gamma, seed, masked=masked)
    gen = torch.Generator().manual_seed(seed + 1)
    reference = _allowed_random_policy(model, 1, gen)[0]
    policy = _flipped(model, reference, changed, gen)
    policies = policy[None]
    if stochastic:
        mix = torch.rand(1, S, A, generator=gen, dtype=torch.float64)
        if model.action_mask is not None:
            mix = mix * model.action_mask
        policies = mix / mix.sum(-1, keepdim=True)
    R = torch.randn(3, S, generator=gen, dtype=torch.float64)
    sol = ReferenceInverse(model, reference).evaluate(policies, R)
    assert (sol.values - _dense_values(model, policies, R)).abs().max() < 1e-8


@settings(max_examples=40)
@given(S=st.integers(2, 12), A=st.integers(1, 4), gamma=st.floats(0.05, 0.99), seed=st.integers(0, 2**16),
       changed=st.floats(0.0, 1.0), masked=st.booleans())
def test_property_derived_inverse_equals_a_fresh_one(S, A, gamma, seed, changed, masked):
    model = _random_mdp(S, A, gamma, seed, masked=masked)
    gen = torch.Generator().manual_seed(seed + 3)
    base_policy = _allowed_random_policy(model, 1, gen)[0]
    policy = _flipped(model, base_policy, changed, gen)
    fresh = ReferenceInverse(model, policy)
    derived = ReferenceInverse(model, policy, ReferenceInverse(model, base_policy))
    scale = float(fresh._t.G.abs().max())
    assert (derived._t.G - fresh._t.G).abs().max() <= 1e-9 * scale
    R = torch.randn(2, S, generator=gen, dtype=torch.float64)
    assert (derived.evaluate(policy[None], R).values - _dense_values(model, policy[None], R)).abs().max() < 1e-8


@given(base=st.one_of(st.none(), st.integers(), st.text(max_size=3), st.sampled_from(["other model"])))
@settings(max_examples=20)
def test_property_a_bad_base_is_named(base):
    model = _random_mdp(6, 3, 0.9, seed=1)
    reference = _first_allowed(model)
    if base == "other model":
        base = ReferenceInverse(_random_mdp(6, 3, 0.9, seed=2), reference)
    if base is None:
        assert not ReferenceInverse(model, reference, base).derived
        return
    with pytest.raises(ValueError, match="^base: got "):
        ReferenceInverse(model, reference, base)


@settings(max_examples=40)
@given(S=st.integers(2, 10), A=st.integers(1, 4), seed=st.integers(0, 2**16), masked=st.booleans(),
       scale=st.sampled_from([0.0, 1e-9, 1.0, 100.0]))
def test_property_near_sets_equal_the_certified_sets(S, A, seed, masked, scale):
    model = _random_mdp(S, A, 0.9, seed, masked=masked)
    gen = torch.Generator().manual_seed(seed + 2)
    R = scale * torch.randn(4, S, generator=gen, dtype=torch.float64)
    start = _allowed_random_policy(model, 1, gen)[0]
    found = optimal_policies_near(model, R, start)
    plain = optimal_policies(model, R)
    # where value iteration certifies, the sets are the same facts about Q*; where it cannot (a gap
    # within its error of tie_tol: scale 1e-9) it decides at its residual stop, and the exact values
    # here may certify instead (more sets certified, never fewer)
    cert = plain.certified
    assert torch.equal(found.sets.optimal_actions[cert], plain.optimal_actions[cert])
    assert bool(found.sets.certified[cert].all())


@pytest.mark.slow
def test_sepsis_near_route_matches_the_iterative_result():
    pytest.importorskip("icu_sepsis")
    from kdbirl.envs.sepsis import Sepsis

    model = Sepsis({"inadmissible": "restrict", "gamma": 0.9}).model()
    gen = torch.Generator().manual_seed(0)
    w = torch.rand(4, dtype=torch.float64, generator=gen) * 2 - 1
    mean = w @ model.features.T
    samples = (w + 0.3 * torch.randn(30, 4, dtype=torch.float64, generator=gen)) @ model.features.T
    start = optimal_policies(model, mean[None]).first_action[0]
    found = optimal_policies_near(model, samples, start, evaluate=mean)
    plain = optimal_policies(model, samples)
    assert torch.equal(found.sets.optimal_actions, plain.optimal_actions)
    iterative = policy_evaluation(model, found.policies, mean, tol=1e-10, route="iterative")
    assert (found.values - iterative).abs().max() <= 2e-10
