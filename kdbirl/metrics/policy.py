"""Policy metrics: EVD, posterior EVD, normalised EVD, 0-1 action loss.

Optimal action sets come from :func:`kdbirl.mdp.optimality.optimal_policies`
(value iteration stopped once the sets are certified; a posterior's samples
start from the values of their mean); returns from
:func:`kdbirl.mdp.planning.policy_evaluation` (no dense solve; its rule picks the doubling, a
sparse direct solve per distinct policy, or sweeps: ``docs/evaluation.md``). On stochastic
models whose dense tables fit (ICU-Sepsis), the posterior EVD solves its samples by policy
iteration near their mean's optimal policy, with exact low-rank evaluations
(:mod:`kdbirl.mdp.lowrank`: the same certified sets, returns to ``1e-10``), and the other
metrics reuse that reference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from kdbirl.mdp.model import TabularMDP
from kdbirl.metrics._common import _as_output, _probabilities, _state_reward
from kdbirl.mdp.optimality import OptimalPolicies, optimal_policies
from kdbirl.mdp.lowrank import ReferenceInverse, optimal_policies_near
from kdbirl.mdp.lowrank import fits as lowrank_fits
from kdbirl.mdp.planning import policy_evaluation, uniform_policy
from kdbirl.posterior import Posterior
from kdbirl.mdp.checks import check_reward
from kdbirl.validate import check_float, check_int

_SOLVE_CACHE = 4
"""Solves remembered per model: the standard metric set asks for the true reward's and
the estimate's action sets several times (EVD, nEVD, action loss)."""


def _solve(model: TabularMDP, rewards: Tensor, tie_tol: float, initial_values: Tensor | None = None) -> OptimalPolicies:
    """Optimal action sets of rewards ``[K, S]``, remembered for the last few calls on ``model``."""
    cache = getattr(model, "_metric_solves", None)
    if cache is None:
        cache = []
        object.__setattr__(model, "_metric_solves", cache)
    for R, tol, result in cache:
        if tol == tie_tol and R.shape == rewards.shape and torch.equal(R, rewards):
            return result
    latest = ReferenceInverse.latest(model) if initial_values is None and _near_route(model) else None
    if latest is not None:  # near the posterior EVD's reference (the same certified sets, fewer sweeps)
        result = optimal_policies_near(model, rewards, latest.reference, tie_tol=tie_tol).sets
    else:
        result = optimal_policies(model, rewards, tie_tol=tie_tol, initial_values=initial_values)
    cache.append((rewards.clone(), tie_tol, result))
    del cache[:-_SOLVE_CACHE]
    return result


def _optimal_policy(model: TabularMDP, rewards: Tensor, tie_tol: float) -> Tensor:
    """``[K, S, A]`` uniform-over-ties optimal policies of rewards ``[K, S]``."""
    return _solve(model, rewards, tie_tol).policy


def _deterministic_equivalent(model: TabularMDP, policies: Tensor) -> tuple[Tensor, Tensor] | None:
    """``([K, S] deterministic policies, [K] bool)``: for each of ``policies [K, S, A]`` the
    deterministic policy with the same ``P_pi``, and whether there is one; ``None`` on a
    stochastic model.

    On a deterministic model a policy that mixes only actions leading to the
    same next state (Gridworld's ``stay`` and a move into a wall tie in every
    edge state) moves like the deterministic policy taking any one of them,
    which :func:`policy_evaluation` solves by doubling instead of sweeps.
    """
    index = model.successors()[0]
    if index.shape[-1] != 1:
        return None
    nxt = index[..., 0]  # [S, A]
    used = policies > 0
    big = torch.iinfo(torch.long).max
    lo = torch.where(used, nxt, big).amin(-1)
    hi = torch.where(used, nxt, -1).amax(-1)
    return used.to(torch.int8).argmax(-1), (lo == hi).all(-1)


def _returns(model: TabularMDP, policies: Tensor, reward: Tensor,
             reference: Tensor | ReferenceInverse | None = None) -> Tensor:
    """``[K]`` exact returns ``rho0^T V^pi_R`` of policies ``[K, S, A]`` under one reward ``[S]``
    (each distinct policy evaluated once: a concentrated posterior's samples share a few).

    With ``reference`` (a deterministic policy ``[S]`` the policies are near, or its inverse) on
    a stochastic model where its dense tables fit, by :class:`kdbirl.mdp.lowrank.ReferenceInverse`
    (a ``d x d`` solve per policy that differs from it at ``d`` states, certified to ``1e-10``):
    the posterior EVD passes its mean's policy, and EVD and the optimal return the model's last
    reference, if the posterior EVD made one (the same values to ``1e-10`` as without)."""
    if policies.shape[0] > 1:
        distinct, inverse = torch.unique(policies, dim=0, return_inverse=True)
        if distinct.shape[0] < policies.shape[0]:
            return _returns(model, distinct, reward, reference)[inverse]
    if reference is not None and _near_route(model):
        inverse = reference if isinstance(reference, ReferenceInverse) else ReferenceInverse.of(model, reference)
        values = inverse.evaluate(policies, reward[None], tol=_RETURN_TOL).values
        return values @ model.start_distribution
    det = _deterministic_equivalent(model, policies)
    if det is None:
        return policy_evaluation(model, policies, reward) @ model.start_distribution
    actions, exact = det
    out = torch.empty(policies.shape[0], dtype=torch.float64)
    if bool(exact.any()):  # by doubling
        out[exact] = policy_evaluation(model, actions[exact], reward) @ model.start_distribution
    if not bool(exact.all()):  # genuine ties between different next states: by sweeps
        out[~exact] = policy_evaluation(model, policies[~exact], reward) @ model.start_distribution
    return out


_RETURN_TOL = 1e-10
"""Error bound of every value behind a return (:func:`kdbirl.mdp.planning.policy_evaluation`'s default)."""


def _near_route(model: TabularMDP) -> bool:
    """Whether the posterior EVD solves its samples near their mean's policy (:mod:`kdbirl.mdp.lowrank`):
    on stochastic models whose dense tables fit (deterministic ones have the doubling)."""
    return model.successors().index.shape[-1] != 1 and lowrank_fits(model)


def _optimal_return(model: TabularMDP, true_reward: Tensor, tie_tol: float) -> Tensor:
    """Scalar exact optimal return ``rho0^T V^{pi*}_{R*}`` (the last one is cached on the model:
    the standard metric set asks for it four times)."""
    cached = getattr(model, "_optimal_return_cache", None)
    if cached is not None and cached[1] == tie_tol and torch.equal(cached[0], true_reward):
        return cached[2]
    value = _returns(model, _optimal_policy(model, true_reward[None], tie_tol), true_reward,
                     ReferenceInverse.latest(model))[0]
    object.__setattr__(model, "_optimal_return_cache", (true_reward.clone(), tie_tol, value))
    return value


def _uniform_return(model: TabularMDP, true_reward: Tensor) -> Tensor:
    """Scalar exact return of the uniform policy (the last one cached on the model: every
    method's nEVD asks for it)."""
    cached = getattr(model, "_uniform_return_cache", None)
    if cached is not None and torch.equal(cached[0], true_reward):
        return cached[1]
    value = _returns(model, uniform_policy(model)[None], true_reward, ReferenceInverse.latest(model))[0]
    object.__setattr__(model, "_uniform_return_cache", (true_reward.clone(), value))
    return value


def truth_returns(model: TabularMDP, true_reward: Tensor, *, tie_tol: float = 1e-8) -> tuple[float, float]:
    """``(optimal, uniform)``: the exact returns of the true reward's optimal policy and of the
    uniform-random policy under it, the two references every method's EVD and nEVD subtract from.

    They depend on the truth only, not on any method, so the harness computes them once per run
    (recorded as the run's ``truth_metrics_s``) before it scores the methods; both are cached on
    ``model`` for the last truth, so each method's metrics then reuse them (on ICU-Sepsis they
    cost about as much as one method's own posterior EVD). On a model the low-rank route serves
    (:mod:`kdbirl.mdp.lowrank`) it also factors the truth's optimal policy as a reference, from
    which each method's posterior-mean reference near it is derived (``S^2 d`` work instead of a
    fresh ``2 S^3`` inverse per method).

    Args:
        model: the tabular model.
        true_reward: ``[S]`` the true reward.
        tie_tol: as for :func:`evd`.
    """
    r_true = _state_reward("true_reward", true_reward, model)
    tie_tol = check_float("tie_tol", tie_tol, low=0.0)
    if _near_route(model):  # the truth's policy, factored once: each method's reference near it is derived from it
        ReferenceInverse.of(model, _solve(model, r_true[None], tie_tol).first_action[0])
    return float(_optimal_return(model, r_true, tie_tol)), float(_uniform_return(model, r_true))


def evd(
    model: TabularMDP,
    true_reward: Tensor,
    estimated_reward: Tensor,
    *,
    tie_tol: float = 1e-8,
) -> float | Tensor:
    """Expected value difference (BIRL's Theorem 3).

    ``EVD = rho0^T V^{pi*}_{R*} - rho0^T V^{pi_hat}_{R*} >= 0``, with ``pi*``
    optimal for the true reward and ``pi_hat`` optimal for the estimate, both
    evaluated exactly under the true reward. ``pi_hat`` breaks near-ties of its
    ``Q`` (within ``tie_tol``) uniformly, so the EVD is the expectation over
    the optimal agent's random tie-breaking: a constant estimate gives the
    uniform-random policy. Negative rounding (``pi_hat`` as good as ``pi*``)
    is clamped to 0.

    Args:
        model: the tabular model (``rho0`` is its start distribution).
        true_reward: ``[S]`` the true reward ``R*``.
        estimated_reward: ``[S]`` one estimate or ``[K, S]`` a batch.
        tie_tol: actions within this of the best ``Q`` count as tied.

    Returns:
        A float for an ``[S]`` estimate, a ``[K]`` float64 tensor for a batch.
    """
    r_true = _state_reward("true_reward", true_reward, model)
    r_hat = check_reward("estimated_reward", estimated_reward, model.n_states)
    single = r_hat.ndim == 1
    r_hat = r_hat.reshape(-1, model.n_states)
    best = _optimal_return(model, r_true, tie_tol)
    achieved = _returns(model, _optimal_policy(model, r_hat, tie_tol), r_true, ReferenceInverse.latest(model))
    return _as_output((best - achieved).clamp_min(0.0), single)


def _systematic_subsample(weights: Tensor, max_samples: int) -> tuple[Tensor, Tensor]:
    """Deterministic systematic resampling: ``(indices [M], weights [M])``.

    Takes the samples at the weight-CDF midpoints ``(i + 1/2) / max_samples``
    and merges repeats, so unweighted samples are thinned evenly across the
    (chain-major) array and weighted ones keep their mass.
    """
    cdf = torch.cumsum(weights, 0)
    u = (torch.arange(max_samples, dtype=torch.float64) + 0.5) / max_samples * cdf[-1]
    picked = torch.searchsorted(cdf, u).clamp(max=weights.shape[0] - 1)
    indices, counts = torch.unique(picked, return_counts=True)
    return indices, counts.to(torch.float64) / max_samples


def _evd_subsample(weights: Tensor, max_samples: int) -> tuple[Tensor, Tensor]:
    """``(indices [M], weights [M])`` of the samples posterior EVD averages over."""
    keep = torch.nonzero(weights > 0).squeeze(-1)
    if keep.shape[0] > max_samples:
        return _systematic_subsample(weights, max_samples)
    return keep, weights[keep]


@dataclass(frozen=True)
class PosteriorEVD:
    """A posterior EVD and its Monte Carlo error (:func:`posterior_evd_estimate`)."""

    value: float
    """The weighted mean EVD over the samples used (>= 0)."""
    standard_error: float
    """Monte Carlo standard error of ``value`` (the samples used as a draw from the posterior)."""
    samples: int
    """Samples (positions of the subsample) the mean is over."""
    solves: int
    """Distinct rewards solved: those of the samples used, and with ``rel_se`` those of the blocks
    solved ahead of the stop (at most :data:`_AHEAD_GROWTH` times the samples checked before it)."""


_EVD_BLOCK = 16
"""Samples added per step of the adaptive posterior EVD."""


def _spread_order(n: int) -> Tensor:
    """``[n]`` a permutation whose every prefix is spread evenly over ``range(n)``
    (the base-2 radical inverse of each index, sorted; ties cannot occur)."""
    i = torch.arange(n, dtype=torch.long)
    radical = torch.zeros(n, dtype=torch.float64)
    scale, rest = 0.5, i.clone()
    while bool((rest > 0).any()):
        radical += (rest & 1).to(torch.float64) * scale
        rest, scale = rest >> 1, scale / 2
    return torch.argsort(radical)


def _weighted_standard_error(w: Tensor, x: Tensor) -> float:
    """Standard error of the self-normalised weighted mean of ``x [k]`` under weights ``w [k]``
    (``s / sqrt(k)`` for equal weights; ``inf`` for one sample)."""
    k = x.shape[0]
    if k < 2:
        return float("inf")
    p = w / w.sum()
    mean = p @ x
    return float(((p.square() @ (x - mean).square()) * k / (k - 1)).sqrt())


_AHEAD_GROWTH = 4
"""The adaptive posterior EVD solves ahead to at most this many times the draws it has checked."""


def _solve_ahead(used: int, M: int, value: float, se: float, rel_se: float | None) -> int:
    """How far into the draw order to solve when the check at ``used`` draws needs draws not yet
    solved: ``used``, or, after a failed check at ``used - 16`` (``value``, ``se``), the count at
    which ``se`` would reach ``rel_se * value`` by its ``1 / sqrt(n)`` law, in whole blocks, at most
    :data:`_AHEAD_GROWTH` times the draws checked. The checks still come every 16 draws, so the
    estimate and the draws it uses are the same; one batched solve of 48 costs about 60 % of three
    of 16 (ICU-Sepsis: 0.074 s for 64 draws at once against 0.118 s in four calls)."""
    checked = used - _EVD_BLOCK
    if rel_se is None or checked <= 0 or not value > 0.0 or not math.isfinite(se):
        return used
    predicted = checked * (se / (rel_se * value)) ** 2
    blocks = math.ceil(min(predicted, _AHEAD_GROWTH * checked) / _EVD_BLOCK)
    return min(M, max(used, blocks * _EVD_BLOCK))


def posterior_evd_estimate(
    model: TabularMDP,
    true_reward: Tensor,
    reward_samples: Tensor | Posterior,
    weights: Tensor | None = None,
    *,
    max_samples: int = 1000,
    rel_se: float | None = None,
    tie_tol: float = 1e-8,
) -> PosteriorEVD:
    """Posterior average of the per-sample EVD, ``E_post[EVD(R*, R)]``, with its Monte Carlo error.

    When there are more than ``max_samples`` samples with positive weight,
    the average is taken over a deterministic systematic subsample (the
    samples at the weight-CDF midpoints ``(i + 1/2) / max_samples``, repeats
    merged), which thins unweighted chains evenly and keeps the mass of
    weighted (grid) posteriors; the same input always gives the same number.
    Identical samples (MCMC rejections, SMC duplicates) are solved once.

    With ``rel_se`` the subsample is taken in blocks of 16 in an order whose
    every prefix is spread over the whole (chain-major) array (base-2
    radical inverse), and the average stops once its standard error is at
    most ``rel_se`` times its value (both 0 when the samples used agree
    exactly), or when the subsample is used up. Each sample costs an MDP
    solve, so a concentrated posterior at large S needs a few blocks
    instead of ``max_samples`` solves. Without it every sample of the
    subsample is used, in one batched solve.

    Args:
        model: the tabular model.
        true_reward: ``[S]`` the true reward.
        reward_samples: ``[N, S]`` posterior reward samples, or a
            :class:`Posterior` (its weights are used; of a lazy one only the
            subsample's rewards are formed).
        weights: ``[N]`` non-negative sample weights (normalised here), or
            ``None`` for equal weights; not with a :class:`Posterior`.
        max_samples: the most samples used.
        rel_se: the relative standard error to stop at (``> 0``), or ``None``.
        tie_tol: see :func:`evd`.
    """
    max_samples = check_int("max_samples", max_samples, minimum=1)
    if rel_se is not None:
        rel_se = check_float("rel_se", rel_se, low=0.0, low_open=True)
    if isinstance(reward_samples, Posterior):
        if weights is not None:
            raise ValueError("weights: got weights and a Posterior, expected the Posterior's own")
        post = reward_samples
        if post.num_states != model.n_states:
            raise ValueError(f"reward_samples: has {post.num_states} states, expected the model's {model.n_states}")
        keep, w_keep = _evd_subsample(post.sample_weights, max_samples)
        rows = post.rewards_at(keep)
    else:
        samples = check_reward("reward_samples", reward_samples, model.n_states)
        if samples.ndim != 2 or samples.shape[0] == 0:
            raise ValueError(f"reward_samples: got shape {tuple(samples.shape)}, expected [N >= 1, {model.n_states}]")
        N = samples.shape[0]
        w = torch.full((N,), 1.0 / N, dtype=torch.float64) if weights is None else _probabilities("weights", weights, N)
        keep, w_keep = _evd_subsample(w, max_samples)
        rows = samples[keep]
    unique, inverse = torch.unique(rows, dim=0, return_inverse=True)
    w_unique = torch.zeros(unique.shape[0], dtype=torch.float64).index_add_(0, inverse, w_keep)
    r_true = _state_reward("true_reward", true_reward, model)
    # the samples start near their own values: from the value of their mean's optimal policy
    # under each sample's reward where that is cheap (doubling, on a deterministic model; 40 %
    # fewer sweeps than the next option on Gridworld at l = 64), else from the mean's values
    mean_reward = (w_unique / w_unique.sum()) @ unique
    mean_solve = _solve(model, mean_reward[None], tie_tol)
    by_doubling = model.successors().index.shape[-1] == 1
    near = _near_route(model)

    def start(rewards: Tensor) -> Tensor:
        if by_doubling:
            return policy_evaluation(model, mean_solve.first_action, rewards)
        return mean_solve.values
    if near:  # the samples' reference (before the optimal return, which then uses it too)
        ReferenceInverse.of(model, mean_solve.first_action[0])
    best = _optimal_return(model, r_true, tie_tol)
    M = keep.shape[0]
    order = _spread_order(M) if rel_se is not None else torch.arange(M)
    per_unique = torch.full((unique.shape[0],), float("nan"), dtype=torch.float64)
    used = solved_to = 0
    value = se = float("nan")
    while used < M:
        used = M if rel_se is None else min(M, used + _EVD_BLOCK)
        if used <= solved_to:  # solved ahead already: only the check below
            need = torch.empty(0, dtype=torch.long)
        else:
            solved_to = _solve_ahead(used, M, value, se, rel_se)
            need = torch.unique(inverse[order[:solved_to]])
            need = need[per_unique[need].isnan()]
        if need.numel():
            # (not through the solve cache: these are used once, and would evict the point estimates)
            if near:  # policy iteration from the mean's policy, exact low-rank evaluations (docs/evaluation.md)
                reference = mean_solve.first_action[0]
                found = optimal_policies_near(model, unique[need], reference, tie_tol=tie_tol, tol=_RETURN_TOL,
                                              evaluate=r_true)
                returns = found.values @ model.start_distribution
                other = ~found.same_moves  # genuine ties between different rows: evaluated as they are
                if bool(other.any()):
                    returns[other] = _returns(model, found.sets.policy[other], r_true, reference)
            else:
                policies = optimal_policies(model, unique[need], tie_tol=tie_tol,
                                            initial_values=start(unique[need])).policy
                returns = _returns(model, policies, r_true)
            per_unique[need] = (best - returns).clamp_min(0.0)
        taken = order[:used]
        values, wt = per_unique[inverse[taken]], w_keep[taken]
        value = float(wt @ values / wt.sum())
        se = _weighted_standard_error(wt, values) if M > 1 else 0.0  # one sample: the subsample itself
        if rel_se is not None and se <= rel_se * value:
            break
    if used == M:  # the whole subsample: the mean over distinct samples, as before the adaptive estimate
        solved = ~per_unique.isnan()
        value = float(w_unique[solved] @ per_unique[solved] / w_unique[solved].sum())
    return PosteriorEVD(value, se, used, int((~per_unique.isnan()).sum()))


def posterior_evd(
    model: TabularMDP,
    true_reward: Tensor,
    reward_samples: Tensor | Posterior,
    weights: Tensor | None = None,
    *,
    max_samples: int = 1000,
    rel_se: float | None = None,
    tie_tol: float = 1e-8,
) -> float:
    """Posterior average of the per-sample EVD, ``E_post[EVD(R*, R)]`` (a float >= 0):
    :attr:`PosteriorEVD.value` of :func:`posterior_evd_estimate` (same arguments)."""
    return posterior_evd_estimate(model, true_reward, reward_samples, weights, max_samples=max_samples,
                                  rel_se=rel_se, tie_tol=tie_tol).value


def normalized_evd(
    model: TabularMDP,
    true_reward: Tensor,
    estimated_reward: Tensor,
    *,
    tie_tol: float = 1e-8,
    gap_tol: float = 1e-12,
) -> float | Tensor:
    """EVD divided by the optimal return's lead over the uniform-random policy.

    ``nEVD = EVD / (rho0^T V^{pi*}_{R*} - rho0^T V^{unif}_{R*})``, ``unif`` uniform over
    the actions agents may take (:func:`kdbirl.mdp.planning.uniform_policy`): 0 for an
    optimal ``pi_hat``, 1 for one exactly as good as acting at random (a
    constant estimate, whose ties make ``pi_hat`` uniform, scores 1), and above
    1 for a ``pi_hat`` worse than random (it is not capped).

    When the gap is at most ``gap_tol * max(1, |optimal return|)`` (a constant
    true reward, or a model where no policy beats random) every policy is
    optimal, and the nEVD is defined as 0.0.

    Args:
        model, true_reward, estimated_reward, tie_tol: as for :func:`evd`.
        gap_tol: relative size below which the gap counts as zero.

    Returns:
        A float for an ``[S]`` estimate, a ``[K]`` tensor for ``[K, S]``.
    """
    r_true = _state_reward("true_reward", true_reward, model)
    gap_tol = check_float("gap_tol", gap_tol, low=0.0)
    values = evd(model, r_true, estimated_reward, tie_tol=tie_tol)
    single = isinstance(values, float)
    values = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
    best = _optimal_return(model, r_true, tie_tol)
    gap = float(best - _uniform_return(model, r_true))
    if gap <= gap_tol * max(1.0, abs(float(best))):
        return _as_output(torch.zeros_like(values), single)
    return _as_output(values / gap, single)


def action_loss(
    model: TabularMDP,
    true_reward: Tensor,
    estimated_reward: Tensor,
    *,
    tol: float = 1e-8,
) -> float | Tensor:
    """0-1 action loss: share of states where ``pi_hat`` acts suboptimally for ``R*``.

    ``pi_hat`` is the deterministic greedy policy of the estimate (the first
    action, in the model's action order, within ``tol`` of its best ``Q*``;
    :attr:`kdbirl.mdp.optimality.OptimalPolicies.first_action`), so the loss is a
    count, not an expectation over tie-breaking. The optimal set of ``R*``
    holds the actions within ``tol`` of the best ``Q*``, certified by
    :func:`kdbirl.mdp.optimality.optimal_policies`, so value-iteration error does
    not blur the set. States are weighted equally, whatever ``rho0`` is.

    Args:
        model, true_reward, estimated_reward: as for :func:`evd`.
        tol: tie tolerance for both the greedy choice and the optimal set.

    Returns:
        A float in [0, 1] for an ``[S]`` estimate, a ``[K]`` tensor for ``[K, S]``.
    """
    r_true = _state_reward("true_reward", true_reward, model)
    r_hat = check_reward("estimated_reward", estimated_reward, model.n_states)
    single = r_hat.ndim == 1
    r_hat = r_hat.reshape(-1, model.n_states)
    optimal = _solve(model, r_true[None], tol).optimal_actions[0]  # [S, A], exact (certified) sets
    chosen = _solve(model, r_hat, tol).first_action  # [K, S]
    states = torch.arange(model.n_states)
    wrong = ~optimal[states, chosen]
    return _as_output(wrong.to(torch.float64).mean(-1), single)
