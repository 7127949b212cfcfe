"""Maximum causal entropy IRL's numerical core as pure functions (Ziebart et al. 2010).

Convention as :mod:`kdbirl.mdp.planning`: state rewards ``R [K, S]`` received in the
state the agent acts in, infinite horizon, discount ``gamma``. With a confidence
``alpha`` (the inverse temperature; BIRL's and the Boltzmann expert's name):

    Q(s, a) = R(s) + gamma sum_s' P(s' | s, a) V(s')
    V(s)    = (1 / alpha) log sum_a exp(alpha Q(s, a))        (soft Bellman backup)
    pi(a|s) = exp(alpha (Q(s, a) - V(s)))                      (the soft-optimal policy)

The fit maximises the causal log-likelihood of the expert's pairs under ``pi``,
``L(R) = sum_i log pi(a_i | s_i)``. Its gradient in the rewards is a feature-expectation
match (derivation in :func:`reward_gradient`):

    dL/dR = alpha [c + (gamma v - c)^T (I - gamma P_pi)^{-1}]

with ``c`` the expert's visit counts per state and ``v = sum_i P(. | s_i, a_i)`` the
expected successors of its pairs: the empirical counts minus the soft policy's expected
discounted visits from the demonstrations' states, plus those from their successors.
Chained through a linear family ``R = theta @ Phi^T`` it is ``Phi^T dL/dR``: empirical
feature counts minus the soft policy's expected discounted feature counts. For whole
trajectories from the start distribution the successor terms telescope, leaving the
textbook form (empirical discounted feature expectations minus the policy's from the
start states) plus a ``gamma^T`` tail term; the per-pair form here is exact for any
set of pairs, which is what the harness's demonstrations are.

No dense ``S x S`` system is formed: the backup is the model's
(:func:`kdbirl.mdp.planning.backup_operator`, successor lists or CSR) and the visits are
summed with ``P_pi`` in CSR form (:func:`kdbirl.mdp.sparse.policy_matrix`), ``O(nnz(P_pi))``
per term, batched over ``K`` rewards. Written by hand because no maintained library does soft value iteration on
a sparse tabular model in torch (``imitation``'s ``mce_irl`` is dense NumPy, finite
horizon, and pins gymnasium 0.29; ``docs/maxent.md`` compares the two).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from kdbirl.demos import Demonstrations
from kdbirl.mdp.model import TabularMDP
from kdbirl.mdp.planning import PlanningError, backup_operator, sweep_cap
from kdbirl.mdp.checks import check_reward
from kdbirl.mdp.sparse import policy_matrix
from kdbirl.validate import check_float


VisitsRoute = Literal["csr", "padded"]
"""How :func:`discounted_visits` sums its series (both give the same values)."""


@dataclass(frozen=True)
class SoftPlanningResult:
    """Soft values of ``K`` rewards solved together."""

    values: Tensor
    """``[K, S]`` soft state values ``V``."""
    q_values: Tensor
    """``[K, S, A]`` soft action values ``Q`` (``-inf`` at masked actions)."""
    policy: Tensor
    """``[K, S, A]`` the soft-optimal policy ``pi = softmax(alpha Q)``."""
    iterations: int
    """Sweeps performed (the largest over the reward blocks)."""


def soft_value_iteration(model: TabularMDP, rewards: Tensor, *, alpha: float = 1.0, tol: float = 1e-10,
                         max_iter: int | None = None, initial_values: Tensor | None = None) -> SoftPlanningResult:
    """Soft Bellman backups until the sup-norm change of ``V`` is below ``tol``.

    The soft backup contracts by ``gamma`` in the sup norm, as the hard one does, so the
    value error at the stop is below ``tol * gamma / (1 - gamma)``.

    Args:
        model: the tabular model.
        rewards: ``[K, S]`` state rewards (a single ``[S]`` is treated as ``K = 1``).
        alpha: the confidence (inverse temperature), > 0.
        tol: stopping tolerance on ``max |V_{t+1} - V_t|``.
        max_iter: sweep cap; default as :func:`kdbirl.mdp.planning.value_iteration`'s.
        initial_values: ``[K, S]`` warm start (an optimiser's previous iterate).

    Raises:
        PlanningError: not converged within ``max_iter`` sweeps.
    """
    alpha = check_float("alpha", alpha, low=0.0, low_open=True)
    tol = check_float("tol", tol, low=0.0, low_open=True)
    R = check_reward("rewards", rewards, model.n_states).reshape(-1, model.n_states).to(torch.float64)
    S, A, K = model.n_states, model.n_actions, R.shape[0]
    # soft values exceed hard ones by at most log(A) / (alpha (1 - gamma)): the cap must cover it
    span = torch.tensor([float(R.abs().max()) + math.log(A) / alpha], dtype=torch.float64)
    cap = sweep_cap(max_iter, model.gamma, tol, span, minimum=10_000)
    op = backup_operator(model)
    bias = model.action_bias(torch.float64)
    bias = None if bias is None else bias[:, :, None]
    Rt = R.T.contiguous()  # [S, K]
    Vt = Rt.clone() if initial_values is None else initial_values.reshape(K, S).T.to(torch.float64, copy=True).contiguous()
    residual = float("inf")
    for it in range(1, cap + 1):
        Q = Rt[:, None, :] + model.gamma * op(Vt).view(S, A, K)
        if bias is not None:
            Q = Q + bias
        V_new = torch.logsumexp(alpha * Q, dim=1) / alpha
        residual = float((V_new - Vt).abs().max())
        Vt = V_new
        if residual < tol:
            break
    else:
        raise PlanningError(f"soft value iteration did not converge in max_iter={cap} sweeps "
                            f"(residual {residual:.3e} >= tol {tol:.1e})")
    Q = Rt[:, None, :] + model.gamma * op(Vt).view(S, A, K)
    if bias is not None:
        Q = Q + bias
    q_values = Q.permute(2, 0, 1).contiguous()
    policy = torch.softmax(alpha * q_values, dim=-1)
    return SoftPlanningResult(Vt.T.contiguous(), q_values, policy, it)


def discounted_visits(model: TabularMDP, policy: Tensor, start: Tensor, *, tol: float = 1e-10,
                      max_iter: int | None = None, route: VisitsRoute = "csr") -> Tensor:
    """``x = start (I - gamma P_pi)^{-1}``: expected discounted visits of ``policy`` from a start measure.

    ``x = sum_t gamma^t start P_pi^t``, summed until the tail bound
    ``gamma^t ||start P_pi^t||_1 / (1 - gamma)`` is below ``tol`` (per policy): the sum of
    the terms after the last one added is below ``tol`` in the L1 norm. ``start`` may be
    signed (the gradient's ``gamma v - c``) or a distribution (the start distribution:
    then ``x @ Phi`` is the policy's expected discounted feature counts).

    Two routes sum the same series term by term (equal up to the rounding of the sums'
    order, about ``1e-15`` relative; ``tests/baselines/test_maxent.py``):

    - ``"csr"`` (default): ``P_pi`` built once per call as CSR
      (:func:`kdbirl.mdp.sparse.policy_matrix`, block-diagonal over the ``K`` policies, its
      rows the union of a state's successors weighted by the policy) and each term one
      product with its transpose (SciPy's sparse product), ``O(nnz(P_pi))`` per term;
    - ``"padded"``: each term scattered along the model's padded successor lists
      (``[K, S, A, k]`` per term), the route before the CSR one, kept as the benchmark's
      reference (``scripts/bench_maxent.py``). On ICU-Sepsis (``k = 213`` padded entries per
      pair, 93 admissible on average, and the states' successors overlap across actions) a
      term costs about 60 times the CSR one.

    Args:
        model: the tabular model.
        policy: ``[K, S, A]`` stochastic policies.
        start: ``[K, S]`` start measures (or ``[S]``, shared).
        route: ``"csr"`` or ``"padded"`` (above).

    Returns:
        ``[K, S]`` discounted visits.

    Raises:
        PlanningError: the tail bound is still above ``tol`` after ``max_iter`` terms.
        ValueError: an unknown ``route``.
    """
    if route not in ("csr", "padded"):
        raise ValueError(f"route: got {route!r}, expected 'csr' or 'padded'")
    S = model.n_states
    K = policy.shape[0]
    term = start.to(torch.float64).expand(K, S).clone()
    gamma = model.gamma
    cap = sweep_cap(max_iter, gamma, tol, term.abs().sum(-1), minimum=10_000)
    if route == "csr":
        return _visits_csr(model, policy, term, gamma, tol, cap)
    index, prob = model.successors()  # [S, A, k]
    visits = term.clone()
    flat_index = index.reshape(1, -1).expand(K, -1)
    for _ in range(cap):
        flow = (term[:, :, None] * policy)[..., None] * prob  # [K, S, A, k]
        term = gamma * torch.zeros(K, S, dtype=torch.float64).scatter_add_(1, flat_index, flow.reshape(K, -1))
        visits += term
        if float(term.abs().sum(-1).max()) / (1.0 - gamma) < tol:
            return visits
    raise PlanningError(f"discounted visits did not converge in max_iter={cap} sweeps")


def _visits_csr(model: TabularMDP, policy: Tensor, term: Tensor, gamma: float, tol: float, cap: int) -> Tensor:
    """:func:`discounted_visits`' series with ``P_pi`` as SciPy CSR (transposed: the terms are row vectors)."""
    import scipy.sparse as sp  # a core dependency (kdbirl.mdp.direct uses it too)

    K, S = term.shape
    P = policy_matrix(model, policy.to(torch.float64))  # [K S, K S] block-diagonal CSR
    P_t = sp.csr_matrix((P.values().numpy(), P.col_indices().numpy(), P.crow_indices().numpy()),
                        shape=tuple(P.shape)).T.tocsr()
    t = term.reshape(-1).numpy().copy()
    visits = t.copy()
    for _ in range(cap):
        t = gamma * (P_t @ t)
        visits += t
        if float(np.abs(t).reshape(K, S).sum(-1).max()) / (1.0 - gamma) < tol:
            return torch.from_numpy(visits.reshape(K, S))
    raise PlanningError(f"discounted visits did not converge in max_iter={cap} sweeps")


@dataclass(frozen=True)
class ExpertStatistics:
    """What the likelihood and its gradient read of the expert's ``n`` pairs."""

    states: Tensor
    """``[n]`` long ``s_i``."""
    actions: Tensor
    """``[n]`` long ``a_i``."""
    visit_counts: Tensor
    """``[S]`` float64 ``c``: pairs per state."""
    successor_mass: Tensor
    """``[S]`` float64 ``v = sum_i P(. | s_i, a_i)``: the pairs' expected successors."""

    @classmethod
    def from_demonstrations(cls, model: TabularMDP, expert: Demonstrations) -> ExpertStatistics:
        """Validate ``expert`` against ``model`` and merge its pairs.

        Raises:
            ValueError: the set is empty, a state or action is out of range, or a pair
                takes an action the model masks (its likelihood is 0 under every reward).
        """
        S, A = model.n_states, model.n_actions
        expert.validate_for(S, A)
        s, a = expert.states, expert.actions
        if model.action_mask is not None and not bool(model.action_mask[s, a].all()):
            i = int((~model.action_mask[s, a]).nonzero()[0, 0])
            raise ValueError(f"demonstrations.actions: pair {i} takes action {int(a[i])} in state {int(s[i])}, "
                             "which the model masks (likelihood 0 under every reward)")
        counts = torch.bincount(s, minlength=S).to(torch.float64)
        index, prob = model.successors()
        mass = torch.zeros(S, dtype=torch.float64).index_add_(0, index[s, a].reshape(-1), prob[s, a].reshape(-1))
        return cls(s, a, counts, mass)

    def __len__(self) -> int:
        return self.states.shape[0]


def log_likelihood(soft: SoftPlanningResult, expert: ExpertStatistics, alpha: float) -> Tensor:
    """``[K]`` ``L = sum_i log pi(a_i | s_i) = alpha sum_i (Q(s_i, a_i) - V(s_i))``."""
    q = soft.q_values[:, expert.states, expert.actions]
    v = soft.values[:, expert.states]
    return alpha * (q - v).sum(-1)


def reward_gradient(model: TabularMDP, soft: SoftPlanningResult, expert: ExpertStatistics, alpha: float, *,
                    tol: float = 1e-10) -> Tensor:
    """``[K, S]`` ``dL/dR`` of :func:`log_likelihood`, exactly (up to ``tol``).

    Derivation: ``dV(s)/dR = sum_a pi(a|s) dQ(s, a)/dR`` (the soft max's derivative is the
    policy), so ``dV/dR`` is the row ``s`` of ``M = (I - gamma P_pi)^{-1}`` and
    ``dQ(s, a)/dR = e_s + gamma P(. | s, a) M``. Summing ``alpha (dQ(s_i, a_i) - dV(s_i))``
    over the pairs gives ``alpha [c + (gamma v - c) M]`` (see the module docstring); the
    row vector ``(gamma v - c) M`` is :func:`discounted_visits` from the signed start
    ``gamma v - c``.
    """
    start = model.gamma * expert.successor_mass - expert.visit_counts
    visits = discounted_visits(model, soft.policy, start, tol=tol)
    return alpha * (expert.visit_counts + visits)


def expected_feature_counts(model: TabularMDP, policy: Tensor, features: Tensor, *,
                            start: Tensor | None = None, tol: float = 1e-10) -> Tensor:
    """``[K, D]`` expected discounted feature counts ``E[sum_t gamma^t phi(s_t)]`` of ``policy [K, S, A]``
    from ``start [S]`` (default: the model's start distribution), ``features [S, D]``."""
    rho = model.start_distribution if start is None else start
    return discounted_visits(model, policy, rho, tol=tol) @ features.to(torch.float64)


__all__ = [
    "ExpertStatistics", "SoftPlanningResult", "VisitsRoute", "discounted_visits", "expected_feature_counts", "log_likelihood",
    "reward_gradient", "soft_value_iteration",
]
