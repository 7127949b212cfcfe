"""Batched planning on a tabular MDP (torch): value iteration, Q values,
greedy and Boltzmann policies, exact policy evaluation.

Convention: state rewards ``R [K, S]`` received in the state the agent acts
in, ``Q(s, a) = R(s) + gamma * sum_s' P(s' | s, a) V(s')``. Everything is
batched over ``K`` rewards: one sweep of value iteration for all of them is a
single gather-multiply (sparse models such as Gridworld) or one
``(S*A, S) @ (S, K)`` product (dense models).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from kdbirl.validate import check_float, check_int
from kdbirl.envs.mdp import TabularMDP
from kdbirl.rewards import check_reward


class PlanningError(RuntimeError):
    """Value or policy iteration did not converge within its iteration cap."""


@dataclass(frozen=True)
class PlanningResult:
    """Values of ``K`` rewards solved together."""

    values: Tensor
    """``[K, S]`` optimal state values (``[S]`` for a single reward)."""
    q_values: Tensor
    """``[K, S, A]`` optimal action values (``[S, A]`` for a single reward)."""
    iterations: int
    """Sweeps performed."""
    residual: float
    """Largest Bellman residual ``max |V_{t+1} - V_t|`` at the last sweep."""


def _backup_operator(model: TabularMDP):
    """``V [S, K] -> E[V(s') | s, a] [S * A, K]``, the fastest form for the model.

    Deterministic models (one successor per pair) gather rows of ``V``;
    small models use one dense ``(S*A, S) @ (S, K)`` product; large sparse
    ones a CSR product. Measured on 2 cores (scripts/bench_planning.py): dense
    wins up to a few hundred states, CSR beyond. Cached on the model.
    """
    cached = getattr(model, "_backup", None)
    if cached is not None:
        return cached
    S, A = model.n_states, model.n_actions
    index, prob = model.successors()
    if index.shape[-1] == 1:
        rows = index.reshape(S * A)

        def op(V: Tensor) -> Tensor:
            return V.index_select(0, rows)
    elif S <= 256:
        dense = model.transitions.reshape(S * A, S).contiguous()

        def op(V: Tensor) -> Tensor:
            return dense.to(V.dtype) @ V
    else:
        with warnings.catch_warnings():  # torch marks CSR as beta; the product we use is stable
            warnings.simplefilter("ignore", UserWarning)
            csr = model.transitions.reshape(S * A, S).to_sparse_csr()

        def op(V: Tensor) -> Tensor:
            return csr.to(V.dtype) @ V
    object.__setattr__(model, "_backup", op)
    return op


def q_from_values(model: TabularMDP, rewards: Tensor, values: Tensor) -> Tensor:
    """One Bellman backup: ``Q [K, S, A]`` from ``R [K, S]`` and ``V [K, S]``."""
    S, A = model.n_states, model.n_actions
    nxt = _backup_operator(model)(values.T.contiguous()).reshape(S, A, -1).permute(2, 0, 1)
    return rewards[:, :, None] + model.gamma * nxt


_CACHE_BYTES = 4 * 2**20


def _sweeps(model: TabularMDP, Rt: Tensor, Vt: Tensor, tol: float, max_iter: int) -> tuple[Tensor, int, float]:
    """Value iteration on ``[S, k]`` columns until the sup-norm change is below ``tol``."""
    S, A = model.n_states, model.n_actions
    op = _backup_operator(model)
    Rt, Vt = Rt.contiguous(), Vt.contiguous()
    residual = float("inf")
    for it in range(1, max_iter + 1):
        # rewards are state-only, so max_a Q = R + gamma * max_a E[V(s') | s, a]
        V_new = torch.add(Rt, op(Vt).view(S, A, -1).amax(1), alpha=model.gamma)
        residual = float((V_new - Vt).abs().max())
        Vt = V_new
        if residual < tol:
            return Vt, it, residual
    raise PlanningError(
        f"value iteration did not converge in max_iter={max_iter} sweeps (residual {residual:.3e} >= tol {tol:.1e})"
    )


def value_iteration(
    model: TabularMDP,
    rewards: Tensor,
    *,
    tol: float = 1e-10,
    max_iter: int = 10_000,
    initial_values: Tensor | None = None,
) -> PlanningResult:
    """Solve ``K`` MDPs that differ only in their rewards, at once.

    Args:
        model: the tabular model.
        rewards: ``[K, S]`` or ``[S]`` state rewards.
        tol: stop when the sup-norm change of ``V`` in one sweep is below
            ``tol``; the value error is then below ``tol * gamma / (1 - gamma)``.
        max_iter: iteration cap.
        initial_values: optional ``[K, S]`` warm start.

    Raises:
        PlanningError: not converged after ``max_iter`` sweeps.
    """
    tol = check_float("tol", tol, low=0.0, low_open=True)
    max_iter = check_int("max_iter", max_iter, minimum=1)
    R = check_reward("rewards", rewards, model.n_states)
    single = R.ndim == 1
    S, A = model.n_states, model.n_actions
    Rt = R.reshape(-1, S).T.contiguous()  # [S, K]: rows of V are contiguous, which the gathers like
    Vt = Rt.clone() if initial_values is None else initial_values.reshape(-1, S).T.to(R.dtype).contiguous()
    # Solve the rewards in column blocks whose sweep fits in cache: on large grids a
    # whole-batch sweep is memory-bound (l = 32: 5120 x K doubles per sweep).
    block = max(1, _CACHE_BYTES // (S * A * Rt.element_size()))
    iterations, residual = 0, 0.0
    for start in range(0, Rt.shape[1], block):
        cols = slice(start, start + block)
        Vt[:, cols], it, res = _sweeps(model, Rt[:, cols], Vt[:, cols], tol, max_iter)
        iterations, residual = max(iterations, it), max(residual, res)
    it = iterations
    V = Vt.T
    Q = q_from_values(model, R.reshape(-1, S), V)
    if single:
        return PlanningResult(V[0], Q[0], it, residual)
    return PlanningResult(V.contiguous(), Q.contiguous(), it, residual)


def optimal_action_mask(q_values: Tensor, *, tol: float = 1e-8) -> Tensor:
    """``[..., S, A]`` bool: actions within ``tol`` of the best, per state (ties kept)."""
    return q_values >= q_values.amax(-1, keepdim=True) - tol


def greedy_policy(q_values: Tensor, *, tol: float = 1e-8) -> Tensor:
    """Stochastic policy ``[..., S, A]`` uniform over the near-optimal actions.

    Sampling from it is the optimal agent of METHODS.md section 3: greedy in
    ``Q`` with ties (within ``tol``) broken uniformly at random.
    """
    mask = optimal_action_mask(q_values, tol=tol).to(q_values.dtype)
    return mask / mask.sum(-1, keepdim=True)


def deterministic_greedy(q_values: Tensor, *, tol: float = 1e-8) -> Tensor:
    """``[..., S]`` long: the first near-optimal action per state."""
    return optimal_action_mask(q_values, tol=tol).to(torch.int8).argmax(-1)


def boltzmann_policy(q_values: Tensor, alpha: float) -> Tensor:
    """``pi(a|s) ~ exp(alpha Q(s, a))``, ``[..., S, A]``."""
    alpha = check_float("alpha", alpha, low=0.0, low_open=True)
    return torch.softmax(alpha * q_values, dim=-1)


def policy_transitions(model: TabularMDP, policy: Tensor) -> Tensor:
    """``P_pi [K, S, S]`` of policies ``[K, S, A]`` (or deterministic ``[K, S]``)."""
    P = model.transitions.to(torch.float64)
    if policy.dtype in (torch.int64, torch.int32, torch.int8):
        policy = torch.nn.functional.one_hot(policy.long(), model.n_actions).to(torch.float64)
    return torch.einsum("ksa,sat->kst", policy.to(torch.float64), P)


def policy_evaluation(model: TabularMDP, policy: Tensor, rewards: Tensor) -> Tensor:
    """Exact values ``V^pi = (I - gamma P_pi)^{-1} R``.

    Args:
        policy: ``[K, S, A]`` stochastic or ``[K, S]`` deterministic (or unbatched).
        rewards: ``[K, S]`` or ``[S]`` (broadcast over the policies).

    Returns:
        ``[K, S]`` values (``[S]`` if both inputs are unbatched).
    """
    single = policy.ndim == (2 if policy.is_floating_point() else 1)
    pol = policy[None] if single else policy
    R = check_reward("rewards", rewards, model.n_states)
    P_pi = policy_transitions(model, pol)
    K, S = P_pi.shape[0], model.n_states
    eye = torch.eye(S, dtype=torch.float64).expand(K, S, S)
    R = R.expand(K, S) if R.ndim == 1 else R
    V = torch.linalg.solve(eye - model.gamma * P_pi, R.unsqueeze(-1)).squeeze(-1)
    return V[0] if single and rewards.ndim == 1 else V


def policy_q_values(model: TabularMDP, policy: Tensor, rewards: Tensor) -> Tensor:
    """``Q^pi [K, S, A]`` by exact policy evaluation then one backup."""
    R = check_reward("rewards", rewards, model.n_states)
    V = policy_evaluation(model, policy, R)
    return q_from_values(model, R.reshape(-1, model.n_states), V.reshape(-1, model.n_states))


def expected_return(model: TabularMDP, policy: Tensor, rewards: Tensor) -> Tensor:
    """``rho0^T V^pi_R``: ``[K]`` (or a scalar)."""
    return policy_evaluation(model, policy, rewards) @ model.start_distribution


@dataclass(frozen=True)
class PolicyIterationResult:
    """Optimal deterministic policies of ``K`` rewards solved together."""

    policy: Tensor
    """``[K, S]`` long (``[S]`` for a single reward)."""
    values: Tensor
    """``[K, S]`` exact values of ``policy``."""
    q_values: Tensor
    """``[K, S, A]`` action values of ``policy``; ``Q*`` up to ``tol / (1 - gamma)``."""
    iterations: int
    """Policy evaluations performed."""


def policy_iteration(
    model: TabularMDP,
    rewards: Tensor,
    *,
    initial_policy: Tensor | None = None,
    tol: float = 1e-10,
    max_iter: int = 1000,
) -> PolicyIterationResult:
    """Howard's policy iteration: evaluate exactly, improve greedily, until stable.

    A state switches action only if its current action is more than ``tol``
    below the best, so ties never cycle and the returned policy is greedy for
    its own values within ``tol``; then ``||V* - V^pi|| <= tol / (1 - gamma)``.

    Args:
        model: the tabular model.
        rewards: ``[K, S]`` or ``[S]`` state rewards.
        initial_policy: ``[K, S]`` or ``[S]`` long warm start; all-``stay``
            (action 0) when omitted.
        tol: greediness tolerance on ``Q``.
        max_iter: cap on policy evaluations.

    Raises:
        PlanningError: still improving after ``max_iter`` evaluations.
    """
    tol = check_float("tol", tol, low=0.0)
    max_iter = check_int("max_iter", max_iter, minimum=1)
    R = check_reward("rewards", rewards, model.n_states)
    single = R.ndim == 1
    R = R.reshape(-1, model.n_states)
    if initial_policy is None:
        pi = torch.zeros(R.shape, dtype=torch.long)
    else:
        pi = torch.as_tensor(initial_policy).long().reshape(-1, model.n_states).expand(R.shape).clone()
        if (pi < 0).any() or (pi >= model.n_actions).any():
            raise ValueError(f"initial_policy: actions must lie in [0, {model.n_actions})")
    for it in range(1, max_iter + 1):
        V = policy_evaluation(model, pi, R)
        Q = q_from_values(model, R, V)
        stable = Q.gather(-1, pi[..., None]).squeeze(-1) >= Q.amax(-1) - tol
        if stable.all():
            break
        pi = torch.where(stable, pi, Q.argmax(-1))
    else:
        raise PlanningError(f"policy iteration did not stabilise in max_iter={max_iter} evaluations")
    if single:
        return PolicyIterationResult(pi[0], V[0], Q[0], it)
    return PolicyIterationResult(pi, V, Q, it)
