"""Metrics shared by every method (METHODS.md section 8).

Pure functions on float64 tensors; the harness calls :func:`summarize` for the
standard set. Conventions:

- Rewards are state rewards ``R [S]`` (or batches ``[K, S]``) received in the
  state the agent acts in, as in :mod:`kdbirl.planning`.
- The policy that is "optimal for" a reward is the project's optimal agent
  (METHODS.md section 3): greedy in ``Q`` with near-ties (within ``tie_tol``)
  broken uniformly at random, i.e. :func:`kdbirl.planning.greedy_policy`.
  Returns of such a policy are therefore expectations over the random
  tie-breaking.
- Values are ``V^pi = (I - gamma P_pi)^{-1} R`` to ``1e-10`` by
  :func:`kdbirl.planning.policy_evaluation` (sweeps on the successor
  structure, no dense solve). Value iteration only picks the policy; the
  optimal return is the value of the optimal greedy policy, evaluated the
  same way, so the two returns an EVD subtracts carry the same kind of error.
"""
from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from kdbirl.validate import as_tensor, check_float, check_int
from kdbirl.diagnostics import seconds_per_ess
from kdbirl.envs.mdp import TabularMDP
from kdbirl.planning import (
    deterministic_greedy,
    greedy_policy,
    optimal_action_mask,
    policy_evaluation,
    policy_q_values,
    value_iteration,
)
from kdbirl.posterior import Posterior
from kdbirl.rewards import check_reward

__all__ = [
    "action_loss", "cosine_similarity", "coverage", "epic_distance", "evd", "normalized_evd", "pearson",
    "posterior_coverage", "posterior_evd", "sbc_histogram", "sbc_ranks", "seconds_per_effective_sample",
    "summarize", "wasserstein1",
]

_DEGENERATE_RTOL = 1e-12
"""A vector counts as constant when its spread is below this times its magnitude."""


# --------------------------------------------------------------------------- helpers


def _state_reward(name: str, reward: Any, model: TabularMDP) -> Tensor:
    """Validate one ``[S]`` state reward."""
    r = check_reward(name, reward, model.n_states)
    if r.ndim != 1:
        raise ValueError(f"{name}: got shape {tuple(r.shape)}, expected [{model.n_states}] (a single reward)")
    return r


def _probabilities(name: str, weights: Any, n: int) -> Tensor:
    """Validate ``[n]`` non-negative weights with a positive sum; return them normalised."""
    w = as_tensor(name, weights, dtype=torch.float64, ndim=1)
    if w.shape[0] != n or (w < 0).any() or float(w.sum()) <= 0:
        raise ValueError(f"{name}: got shape {tuple(w.shape)}, expected [{n}] non-negative values with a positive sum")
    return w / w.sum()


def _optimal_policy(model: TabularMDP, rewards: Tensor, tie_tol: float) -> Tensor:
    """``[K, S, A]`` uniform-over-ties greedy policies of rewards ``[K, S]``."""
    return greedy_policy(value_iteration(model, rewards).q_values, tol=tie_tol)


def _returns(model: TabularMDP, policies: Tensor, reward: Tensor) -> Tensor:
    """``[K]`` exact returns ``rho0^T V^pi_R`` of policies ``[K, S, A]`` under one reward ``[S]``."""
    return policy_evaluation(model, policies, reward) @ model.start_distribution


def _optimal_return(model: TabularMDP, true_reward: Tensor, tie_tol: float) -> Tensor:
    """Scalar exact optimal return ``rho0^T V^{pi*}_{R*}``."""
    return _returns(model, _optimal_policy(model, true_reward[None], tie_tol), true_reward)[0]


def _as_output(values: Tensor, single: bool) -> float | Tensor:
    return float(values[0]) if single else values


def _is_constant(x: Tensor, w: Tensor, scale: float) -> bool:
    """True when ``x`` has (numerically) zero spread under weights ``w``."""
    mean = w @ x
    spread = float((w @ (x - mean).pow(2)).sqrt())
    return spread <= _DEGENERATE_RTOL * max(scale, float(x.abs().max()), 1e-300)


def _weighted_pearson(x: Tensor, y: Tensor, w: Tensor, scale_x: float = 0.0, scale_y: float = 0.0) -> float | None:
    """Weighted Pearson correlation of flat ``x, y`` under probabilities ``w``.

    Returns ``None`` when either vector is constant (the correlation is 0/0);
    callers decide what that means. ``scale_*`` is the magnitude of what the
    vectors were computed from, so rounding noise of a constant counts as constant.
    """
    if _is_constant(x, w, scale_x) or _is_constant(y, w, scale_y):
        return None
    dx, dy = x - w @ x, y - w @ y
    rho = (w @ (dx * dy)) / ((w @ dx.pow(2)).sqrt() * (w @ dy.pow(2)).sqrt())
    return float(rho.clamp(-1.0, 1.0))


# --------------------------------------------------------------------------- policy metrics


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
    achieved = _returns(model, _optimal_policy(model, r_hat, tie_tol), r_true)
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


def posterior_evd(
    model: TabularMDP,
    true_reward: Tensor,
    reward_samples: Tensor,
    weights: Tensor | None = None,
    *,
    max_samples: int = 1000,
    tie_tol: float = 1e-8,
) -> float:
    """Posterior average of the per-sample EVD, ``E_post[EVD(R*, R)]``.

    All samples are solved in one batched value iteration. When there are
    more than ``max_samples`` samples with positive weight, the average is
    taken over a deterministic systematic subsample (the samples at the
    weight-CDF midpoints ``(i + 1/2) / max_samples``, repeats merged), which
    thins unweighted chains evenly and keeps the mass of weighted (grid)
    posteriors; the same input always gives the same number.

    Args:
        model: the tabular model.
        true_reward: ``[S]`` the true reward.
        reward_samples: ``[N, S]`` posterior reward samples.
        weights: ``[N]`` non-negative sample weights (normalised here), or
            ``None`` for equal weights.
        max_samples: the most samples solved.
        tie_tol: see :func:`evd`.

    Returns:
        The weighted mean EVD (a float >= 0).
    """
    samples = check_reward("reward_samples", reward_samples, model.n_states)
    if samples.ndim != 2 or samples.shape[0] == 0:
        raise ValueError(f"reward_samples: got shape {tuple(samples.shape)}, expected [N >= 1, {model.n_states}]")
    max_samples = check_int("max_samples", max_samples, minimum=1)
    N = samples.shape[0]
    w = torch.full((N,), 1.0 / N, dtype=torch.float64) if weights is None else _probabilities("weights", weights, N)
    keep = torch.nonzero(w > 0).squeeze(-1)
    if keep.shape[0] > max_samples:
        keep, w_keep = _systematic_subsample(w, max_samples)
    else:
        w_keep = w[keep]
    per_sample = evd(model, true_reward, samples[keep], tie_tol=tie_tol)
    return float(w_keep @ per_sample / w_keep.sum())


def normalized_evd(
    model: TabularMDP,
    true_reward: Tensor,
    estimated_reward: Tensor,
    *,
    tie_tol: float = 1e-8,
    gap_tol: float = 1e-12,
) -> float | Tensor:
    """EVD divided by the optimal return's lead over the uniform-random policy.

    ``nEVD = EVD / (rho0^T V^{pi*}_{R*} - rho0^T V^{unif}_{R*})``: 0 for an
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
    uniform = torch.full((1, model.n_states, model.n_actions), 1.0 / model.n_actions, dtype=torch.float64)
    gap = float(best - _returns(model, uniform, r_true)[0])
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
    action, in the model's action order, within ``tol`` of its best ``Q``;
    :func:`kdbirl.planning.deterministic_greedy`), so the loss is a count, not
    an expectation over tie-breaking. The optimal set of ``R*`` holds the
    actions within ``tol`` of the best exact ``Q*`` (``Q`` of the optimal
    policy by exact evaluation, so value-iteration error does not blur the
    set). States are weighted equally, whatever ``rho0`` is.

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
    q_true = policy_q_values(model, _optimal_policy(model, r_true[None], tol), r_true)[0]
    optimal = optimal_action_mask(q_true, tol=tol)  # [S, A]
    chosen = deterministic_greedy(value_iteration(model, r_hat).q_values, tol=tol)  # [K, S]
    states = torch.arange(model.n_states)
    wrong = ~optimal[states, chosen]
    return _as_output(wrong.to(torch.float64).mean(-1), single)


# --------------------------------------------------------------------------- reward distances


def pearson(a: Tensor, b: Tensor) -> float:
    """Pearson correlation of two ``[S]`` vectors (e.g. rewards over states).

    A constant vector has no correlation with anything (0/0); the value
    returned then is 0.0.
    """
    x = as_tensor("a", a, dtype=torch.float64, ndim=1)
    y = as_tensor("b", b, dtype=torch.float64, ndim=1)
    if x.shape != y.shape:
        raise ValueError(f"b: got shape {tuple(y.shape)}, expected the shape of a, {tuple(x.shape)}")
    w = torch.full_like(x, 1.0 / x.shape[0])
    rho = _weighted_pearson(x, y, w)
    return 0.0 if rho is None else rho


def _transition_reward(name: str, reward: Any, model: TabularMDP) -> Tensor:
    """``[S, A, S]`` reward ``R(s, a, s')`` from an ``[S]`` state reward or an ``[S, A, S]`` one."""
    S, A = model.n_states, model.n_actions
    r = as_tensor(name, reward, dtype=torch.float64)
    if r.shape == (S,):
        return r[:, None, None].expand(S, A, S)
    if r.shape == (S, A, S):
        return r
    raise ValueError(f"{name}: got shape {tuple(r.shape)}, expected [{S}] or [{S}, {A}, {S}]")


def canonicalize(model: TabularMDP, reward: Tensor) -> Tensor:
    """EPIC's canonically shaped reward under uniform coverage distributions.

    ``C(R)(s, a, s') = R(s, a, s') + E[gamma R(s', A, S') - R(s, A, S') - gamma R(S, A, S')]``
    with ``S, S'`` uniform over states and ``A`` uniform over actions, all
    independent. With ``m(s) = mean_{a, s''} R(s, a, s'')`` and ``M`` the mean
    of ``R`` over all triples this is ``R + gamma m(s') - m(s) - gamma M``.
    For a state reward ``R(s)`` it reduces to ``gamma (R(s') - mean R)``.
    Potential shaping ``gamma Phi(s') - Phi(s)`` canonicalises to
    ``gamma (E Phi(S) - E Phi(S')) = 0`` because ``S`` and ``S'`` share one
    distribution.

    Args:
        model: the tabular model (its ``gamma``, ``S`` and ``A``).
        reward: ``[S]`` state reward or ``[S, A, S]`` transition reward.

    Returns:
        ``[S, A, S]`` float64 canonicalised reward.
    """
    R = _transition_reward("reward", reward, model)
    m = R.mean(dim=(1, 2))  # [S]
    return R + model.gamma * m[None, None, :] - m[:, None, None] - model.gamma * R.mean()


def epic_distance(
    model: TabularMDP,
    reward_a: Tensor,
    reward_b: Tensor,
    *,
    weighting: str = "uniform",
) -> float:
    """EPIC pseudometric (Gleave et al. 2021) between two rewards on the model.

    Canonicalise both rewards (:func:`canonicalize`), then take the Pearson
    distance ``sqrt((1 - rho) / 2)`` of the canonical rewards, with ``rho`` an
    exact weighted correlation over all ``(s, a, s')`` triples:

    - ``weighting="uniform"``: weight ``1 / (S^2 A)`` (``D_S x D_A x D_S'``,
      all uniform). For two state rewards this equals
      ``sqrt((1 - pearson(R_a, R_b)) / 2)``.
    - ``weighting="transitions"``: weight ``P(s' | s, a) / (S A)``, the
      transitions the model can make from uniform states and actions.

    The distance is in [0, 1]; it is 0 for rewards equal up to potential
    shaping and positive scaling, 1 for negated ones. A reward whose canonical
    form is constant (a constant reward, or pure shaping) has no direction:
    two such rewards are at distance 0 (both are equivalent to the zero
    reward), one against a non-constant reward at ``sqrt(1/2)`` (``rho = 0``).

    Args:
        model: the tabular model.
        reward_a, reward_b: ``[S]`` state rewards or ``[S, A, S]`` transition rewards.
        weighting: ``"uniform"`` or ``"transitions"``.

    Returns:
        The distance, a float in [0, 1].
    """
    S, A = model.n_states, model.n_actions
    if weighting == "uniform":
        w = torch.full((S * A * S,), 1.0 / (S * A * S), dtype=torch.float64)
    elif weighting == "transitions":
        w = model.transitions.to(torch.float64).reshape(-1) / (S * A)
    else:
        raise ValueError(f"weighting: got {weighting!r}, expected 'uniform' or 'transitions'")
    R_a = _transition_reward("reward_a", reward_a, model)
    R_b = _transition_reward("reward_b", reward_b, model)
    C_a, C_b = canonicalize(model, R_a).reshape(-1), canonicalize(model, R_b).reshape(-1)
    scale_a, scale_b = float(R_a.abs().max()), float(R_b.abs().max())
    if _is_constant(C_a, w, scale_a) and _is_constant(C_b, w, scale_b):
        return 0.0
    rho = _weighted_pearson(C_a, C_b, w, scale_a, scale_b)
    return math.sqrt(max(0.0, (1.0 - (0.0 if rho is None else rho)) / 2.0))


def cosine_similarity(a: Tensor, b: Tensor) -> float:
    """Cosine similarity of two ``[d]`` parameter vectors (linear rewards' ``beta``).

    A zero vector has no direction; the similarity is then defined as 0.0.
    """
    x = as_tensor("a", a, dtype=torch.float64, ndim=1)
    y = as_tensor("b", b, dtype=torch.float64, ndim=1)
    if x.shape != y.shape:
        raise ValueError(f"b: got shape {tuple(y.shape)}, expected the shape of a, {tuple(x.shape)}")
    norm = float(x.norm() * y.norm())
    if norm == 0.0:
        return 0.0
    return max(-1.0, min(1.0, float(x @ y) / norm))


# --------------------------------------------------------------------------- calibration


def coverage(true_reward: Tensor, lower: Tensor, upper: Tensor) -> float:
    """Share of states whose true reward lies in ``[lower, upper]`` (inclusive).

    Args:
        true_reward, lower, upper: ``[S]`` each.
    """
    r = as_tensor("true_reward", true_reward, dtype=torch.float64, ndim=1)
    lo = as_tensor("lower", lower, dtype=torch.float64, ndim=1)
    hi = as_tensor("upper", upper, dtype=torch.float64, ndim=1)
    if lo.shape != r.shape or hi.shape != r.shape:
        raise ValueError(
            f"lower, upper: got shapes {tuple(lo.shape)}, {tuple(hi.shape)}, expected {tuple(r.shape)} like true_reward"
        )
    return float(((lo <= r) & (r <= hi)).to(torch.float64).mean())


def posterior_coverage(posterior: Posterior, true_reward: Tensor, level: float = 0.9) -> float:
    """Share of states whose true reward lies in the posterior's central ``level`` interval."""
    level = check_float("level", level, low=0.0, high=1.0, low_open=True, high_open=True)
    lo, hi = posterior.credible_interval(level)
    return coverage(true_reward, lo, hi)


def sbc_ranks(true_value: Tensor, samples: Tensor) -> Tensor:
    """Simulation-based calibration ranks: how many posterior samples fall below the truth.

    With the truth drawn from the prior and ``L`` posterior samples given the
    data it generated, a calibrated posterior gives ranks uniform on
    ``{0, ..., L}``. Ties count as not below (``samples < truth``), so a
    posterior with atoms (a grid) biases ranks down.

    Args:
        true_value: ``[*B]`` true values (a scalar, ``[d]``, or ``[M, d]`` for
            ``M`` replicates).
        samples: ``[L, *B]`` posterior samples of each.

    Returns:
        ``[*B]`` long ranks in ``{0, ..., L}``.
    """
    truth = as_tensor("true_value", true_value, dtype=torch.float64)
    draws = as_tensor("samples", samples, dtype=torch.float64)
    if draws.ndim != truth.ndim + 1 or draws.shape[1:] != truth.shape or draws.shape[0] == 0:
        raise ValueError(f"samples: got shape {tuple(draws.shape)}, expected [L >= 1, {', '.join(map(str, truth.shape))}]")
    return (draws < truth).sum(0)


def sbc_histogram(ranks: Tensor, num_samples: int, bins: int | None = None) -> Tensor:
    """Counts of SBC ranks in ``bins`` equal bins of ``{0, ..., num_samples}``.

    Rank ``k`` falls in bin ``floor(k * bins / (num_samples + 1))``; with
    ``bins`` dividing ``num_samples + 1`` every bin covers the same number of
    ranks, so a calibrated posterior gives flat expected counts.

    Args:
        ranks: ranks of any shape (flattened), from :func:`sbc_ranks`.
        num_samples: ``L``, the posterior samples per rank.
        bins: number of bins; ``L + 1`` (one per rank) when omitted.

    Returns:
        ``[bins]`` long counts.
    """
    L = check_int("num_samples", num_samples, minimum=1)
    bins = L + 1 if bins is None else check_int("bins", bins, minimum=1)
    k = torch.as_tensor(ranks).reshape(-1).long()
    if ((k < 0) | (k > L)).any():
        raise ValueError(f"ranks: expected integers in [0, {L}]")
    return torch.bincount(k * bins // (L + 1), minlength=bins)


def _wasserstein1_1d(x: Tensor, y: Tensor, wx: Tensor, wy: Tensor) -> Tensor:
    """Exact ``int |F_x - F_y|`` of two weighted 1-D empirical distributions."""
    values, order = torch.sort(torch.cat([x, y]))
    mass_x = torch.cat([wx, torch.zeros_like(wy)])[order]
    mass_y = torch.cat([torch.zeros_like(wx), wy])[order]
    cdf_gap = (torch.cumsum(mass_x, 0) - torch.cumsum(mass_y, 0))[:-1]
    return (cdf_gap.abs() * torch.diff(values)).sum()


def wasserstein1(
    samples_a: Tensor,
    samples_b: Tensor,
    weights_a: Tensor | None = None,
    weights_b: Tensor | None = None,
) -> float:
    """Wasserstein-1 distance between two (weighted) sample sets.

    For 1-D samples this is exact: the integral of ``|F_a - F_b|`` between the
    weighted empirical CDFs. For ``d``-dimensional samples it is the MARGINAL
    version, the mean over coordinates of the exact 1-D distance between the
    marginals. It ignores dependence between coordinates and is not the joint
    optimal-transport distance: each marginal distance is at most the joint
    (Euclidean) W1, so the mean is a lower bound on it. No exact joint version
    is offered (it needs a transport solver the project does not depend on).

    Args:
        samples_a: ``[N]`` or ``[N, d]``.
        samples_b: ``[M]`` or ``[M, d]`` (same ``d``).
        weights_a, weights_b: ``[N]`` / ``[M]`` non-negative weights
            (normalised here), or ``None`` for equal weights.

    Returns:
        The distance (same units as the samples).
    """
    a = as_tensor("samples_a", samples_a, dtype=torch.float64)
    b = as_tensor("samples_b", samples_b, dtype=torch.float64)
    a = a[:, None] if a.ndim == 1 else a
    b = b[:, None] if b.ndim == 1 else b
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or a.shape[0] == 0 or b.shape[0] == 0:
        raise ValueError(
            f"samples_b: got shapes {tuple(a.shape)} and {tuple(b.shape)}, expected [N >= 1, d] and [M >= 1, d]"
        )
    N, M = a.shape[0], b.shape[0]
    wa = torch.full((N,), 1.0 / N, dtype=torch.float64) if weights_a is None else _probabilities("weights_a", weights_a, N)
    wb = torch.full((M,), 1.0 / M, dtype=torch.float64) if weights_b is None else _probabilities("weights_b", weights_b, M)
    per_coordinate = [_wasserstein1_1d(a[:, j], b[:, j], wa, wb) for j in range(a.shape[1])]
    return float(torch.stack(per_coordinate).mean())


# --------------------------------------------------------------------------- cost


seconds_per_effective_sample = seconds_per_ess
"""Wall time per effective sample: :func:`kdbirl.diagnostics.seconds_per_ess` (its one home)."""


# --------------------------------------------------------------------------- the standard set


def summarize(
    model: TabularMDP,
    true_reward: Tensor,
    posterior: Posterior,
    *,
    true_params: Tensor | None = None,
    level: float = 0.9,
    reference: Posterior | None = None,
    max_samples: int = 1000,
) -> dict[str, float]:
    """The standard metric set of one posterior, as the harness records it.

    ``R_hat`` is the posterior-mean reward. Keys:

    - ``evd``, ``nevd``, ``action_loss``, ``pearson``, ``epic``: of ``R_hat``
      against the true reward (:func:`evd`, :func:`normalized_evd`,
      :func:`action_loss`, :func:`pearson`, :func:`epic_distance`).
    - ``evd_posterior``: :func:`posterior_evd` of the reward samples.
    - ``coverage_<round(100 level)>`` (``coverage_90`` by default):
      :func:`posterior_coverage`.
    - ``cosine``, only when ``true_params`` is given and the posterior has
      parameters: :func:`cosine_similarity` of the mean parameters and the truth.
    - ``w1_reference``, only when a ``reference`` posterior is given: marginal
      :func:`wasserstein1` between the two weighted reward-sample sets,
      averaged over states.

    Returns:
        A dict of floats.
    """
    r_true = _state_reward("true_reward", true_reward, model)
    if posterior.n_states != model.n_states:
        raise ValueError(f"posterior: has {posterior.n_states} states, expected the model's {model.n_states}")
    r_hat = posterior.mean_reward
    out = {
        "evd": evd(model, r_true, r_hat),
        "evd_posterior": posterior_evd(
            model, r_true, posterior.reward_samples, posterior.weights, max_samples=max_samples
        ),
        "nevd": normalized_evd(model, r_true, r_hat),
        "action_loss": action_loss(model, r_true, r_hat),
        "pearson": pearson(r_true, r_hat),
        "epic": epic_distance(model, r_true, r_hat),
        f"coverage_{round(level * 100)}": posterior_coverage(posterior, r_true, level),
    }
    if true_params is not None and posterior.mean_params is not None:
        out["cosine"] = cosine_similarity(posterior.mean_params, true_params)
    if reference is not None:
        if reference.n_states != model.n_states:
            raise ValueError(f"reference: has {reference.n_states} states, expected the model's {model.n_states}")
        out["w1_reference"] = wasserstein1(
            posterior.reward_samples, reference.reward_samples, posterior.weights, reference.weights
        )
    return {k: float(v) for k, v in out.items()}  # type: ignore[arg-type]
