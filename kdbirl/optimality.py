"""Optimal policies of many rewards, certified from value iteration's error bounds.

KD-BIRL's training set and the metrics need the optimal agent's POLICY for
each reward (greedy in ``Q*`` with near-ties within ``tie_tol`` broken
uniformly, METHODS.md section 3), not the values to ``1e-10``. Value
iteration knows, after each sweep, an interval that holds ``V*`` (MacQueen's
bounds), hence how far every action-value gap can still move; once no action
is within that distance of the tie threshold, the set of optimal actions of
every state is decided and the iteration stops. That is typically well before
the value residual reaches ``1e-10``; a reward whose gaps sit on the tie
threshold falls back to that residual stop (see :func:`optimal_policies`).

The sweeps are the ones of :func:`kdbirl.planning.value_iteration` (the
model's backup operator, cache-sized blocks of rewards); rewards whose
policy is certified leave the block, so each reward pays for its own sweeps.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from kdbirl.envs.mdp import TabularMDP
from kdbirl.planning import _CACHE_BYTES, PlanningError, _backup_operator, optimal_action_mask, q_from_values
from kdbirl.rewards import check_reward
from kdbirl.validate import check_float, check_int

_CHECK_EVERY = 4
"""Sweeps between two certification checks (a check costs about two sweeps)."""

_ROUNDING = 64 * torch.finfo(torch.float64).eps
"""Relative rounding allowance added to the slack (the bounds are exact in exact arithmetic
and can be tight, e.g. when a gap approaches ``tie_tol`` as fast as the bound shrinks)."""


@dataclass(frozen=True)
class OptimalPolicies:
    """The optimal actions of ``K`` rewards, and how they were decided."""

    optimal_actions: Tensor
    """``[K, S, A]`` bool: ``a`` is optimal in ``s`` for reward ``k``
    (``Q*(s, a) >= max_b Q*(s, b) - tie_tol``)."""
    values: Tensor
    """``[K, S]`` the last value iterate (within ``value_error`` of ``V*``)."""
    value_error: Tensor
    """``[K]`` a bound on ``max_s |V*(s) - values(s)|``."""
    sweeps: Tensor
    """``[K]`` long value-iteration sweeps each reward took."""
    certified: Tensor
    """``[K]`` bool: the action sets are exact (else decided at the residual stop,
    because some gap lies within the value error of ``tie_tol``)."""

    @property
    def policy(self) -> Tensor:
        """``[K, S, A]`` float64 uniform over the optimal actions (the optimal agent)."""
        mask = self.optimal_actions.to(torch.float64)
        return mask / mask.sum(-1, keepdim=True)

    @property
    def first_action(self) -> Tensor:
        """``[K, S]`` long the first optimal action (:func:`kdbirl.planning.deterministic_greedy`'s choice)."""
        return self.optimal_actions.to(torch.int8).argmax(-1)


def action_classes(model: TabularMDP) -> Tensor:
    """``[S, A]`` long: for each ``(s, a)`` the first action of ``s`` with the same successor row.

    Actions with identical rows (Gridworld's ``stay`` and a move into a wall)
    have identical ``Q`` under every reward, so their gap is exactly zero and
    never needs certifying. Cached on the model.
    """
    cached = getattr(model, "_action_classes", None)
    if cached is not None:
        return cached
    index, prob = model.successors()
    S, A, k = index.shape
    same = torch.ones(S, A, A, dtype=torch.bool)
    for b in range(A):  # a loop over actions keeps the temporaries at [S, A, k]
        same[:, :, b] = ((index == index[:, b : b + 1]) & (prob == prob[:, b : b + 1])).all(-1)
    classes = same.to(torch.int8).argmax(-1)
    object.__setattr__(model, "_action_classes", classes)
    return classes


def _decided(raw: Tensor, backed: Tensor, best: Tensor, best_action: Tensor, classes: Tensor,
             bias: Tensor | None, gamma: float, slack: Tensor, tie_tol: float) -> tuple[Tensor, Tensor]:
    """``(optimal [S, A, n], undecided [n])`` from one sweep's backups.

    ``Q(s, b) - Q(s, a) = gamma (B(s, b) - B(s, a))`` with ``B = P V`` (the
    rewards are state-only); against ``Q*`` each such gap is off by at most
    ``slack = gamma * span`` of the interval holding ``V* - V``, and by
    nothing between actions of one class. ``a`` is optimal iff the largest gap
    to an action outside its class is at most ``tie_tol``: certain when even
    the gap plus the slack is, impossible when the gap minus the slack exceeds it.

    Args:
        raw: ``[S, A, n]`` ``B``.
        backed: ``raw`` with masked actions at ``-inf``.
        best, best_action: ``[S, n]`` its max and argmax over actions.
        classes: ``[S, A]`` :func:`action_classes`.
        slack: ``[n]``.
    """
    S, A, n = backed.shape
    cls = classes[:, :, None].expand(S, A, n)
    best_class = classes.gather(1, best_action)  # [S, n]
    in_best = cls == best_class[:, None, :]  # [S, A, n]
    second = torch.where(in_best, float("-inf"), backed).amax(1)  # best outside the argmax's class
    rival = torch.where(in_best, second[:, None, :], best[:, None, :])  # best outside a's own class
    own = raw.gather(1, cls)  # one value per class, so a class is decided as one
    margin = gamma * (rival - own)
    optimal = margin + slack <= tie_tol
    decided = optimal | (margin - slack > tie_tol)
    if bias is not None:
        allowed = torch.isfinite(bias)[:, :, None]
        optimal, decided = optimal & allowed, decided | ~allowed
    return optimal, ~decided.reshape(S * A, n).all(0)


def _certify_block(model: TabularMDP, R: Tensor, V: Tensor, tie_tol: float, tol: float,
                   max_iter: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Certified value iteration on ``[S, n]`` columns; returns per column
    ``(optimal [n, S, A], V [S, n], error [n], sweeps [n], certified [n])``."""
    S, A = model.n_states, model.n_actions
    n = R.shape[1]
    op, gamma = _backup_operator(model), model.gamma
    c = gamma / (1 - gamma)
    classes = action_classes(model)
    bias = model.action_bias(R.dtype)
    bias3 = None if bias is None else bias[:, :, None]
    out_opt = torch.zeros(n, S, A, dtype=torch.bool)
    out_V, out_err = torch.empty(S, n, dtype=R.dtype), torch.empty(n, dtype=R.dtype)
    out_sweeps, out_cert = torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.bool)
    active = torch.arange(n)
    R, V = R.contiguous(), V.contiguous()
    span = None  # [active] span of the last sweep's change, when the next sweep is checked
    residual = float("inf")
    for it in range(1, max_iter + 1):
        raw = op(V).view(S, A, -1)
        backed = raw if bias3 is None else raw + bias3
        if span is None:
            best = backed.amax(1)
        else:
            best, best_action = backed.max(1)
        V_new = torch.add(R, best, alpha=gamma)
        change = V_new - V
        done = torch.zeros(active.shape[0], dtype=torch.bool)
        if span is not None:  # V* - V lies in c [min, max] of the previous change: certify V's policy
            slack = gamma * c * span + _ROUNDING * scale
            optimal, undecided = _decided(raw, backed, best, best_action, classes, bias, gamma, slack, tie_tol)
            done = ~undecided
            if bool(done.any()):
                cols = active[done]
                out_opt[cols] = optimal[:, :, done].permute(2, 0, 1)
                out_V[:, cols], out_err[cols] = V[:, done], c * prev_bound[done]
                out_sweeps[cols], out_cert[cols] = it, True
        col_residual = change.abs().amax(0)
        converged = (col_residual < tol) & ~done
        if bool(converged.any()):  # the residual stop of value_iteration: decide as it does
            cols = active[converged]
            q = q_from_values(model, R[:, converged].T, V_new[:, converged].T)
            out_opt[cols] = optimal_action_mask(q, tol=tie_tol)
            out_V[:, cols], out_err[cols] = V_new[:, converged], c * col_residual[converged]
            out_sweeps[cols] = it
        residual = float(col_residual.max())
        keep = ~(done | converged)
        if not bool(keep.any()):
            return out_opt, out_V, out_err, out_sweeps, out_cert
        if not bool(keep.all()):
            active, R, V_new, change = active[keep], R[:, keep].contiguous(), V_new[:, keep].contiguous(), change[:, keep]
        V = V_new
        if (it + 1) % _CHECK_EVERY == 0:
            span = change.amax(0) - change.amin(0)
            prev_bound = change.abs().amax(0)
            scale = V_new.abs().amax(0)
        else:
            span = None
    raise PlanningError(f"value iteration did not converge in max_iter={max_iter} sweeps "
                        f"(residual {residual:.3e} >= tol {tol:.1e})")


def optimal_policies(
    model: TabularMDP,
    rewards: Tensor,
    *,
    tie_tol: float = 1e-8,
    tol: float = 1e-10,
    max_iter: int = 10_000,
    initial_values: Tensor | None = None,
) -> OptimalPolicies:
    """The optimal agent's action sets for ``K`` rewards, by certified value iteration.

    After sweep ``t`` (``V_t = T V_{t-1}``) value iteration's MacQueen bounds
    put ``V* - V_t`` between ``c min(V_t - V_{t-1})`` and ``c max(...)``,
    ``c = gamma / (1 - gamma)``, so every gap ``Q*(s, b) - Q*(s, a)`` is
    within ``gamma * c * span(V_t - V_{t-1})`` of the gap computed from
    ``V_t`` (zero between actions with identical successor rows). Every few
    sweeps each reward is checked; when every action of every state is
    provably inside or outside its state's tie set (gap to the best at most
    ``tie_tol``), its sets are final: exactly those of ``Q*``. A reward with a
    gap within the bound of ``tie_tol`` keeps sweeping until its residual is
    below ``tol`` (value iteration's stop), and its sets are then taken from
    that iterate's ``Q``, as :func:`kdbirl.planning.greedy_policy` of
    :func:`~kdbirl.planning.value_iteration` does (``certified`` is False).

    Args:
        model: the tabular model.
        rewards: ``[K, S]`` or ``[S]`` state rewards.
        tie_tol: actions within this of the best ``Q*`` are optimal (ties).
        tol: residual stop for rewards that cannot be certified.
        max_iter: sweep cap.
        initial_values: optional ``[K, S]`` (or ``[S]``) start; the bounds hold from any start.

    Returns:
        :class:`OptimalPolicies` (batched even for one ``[S]`` reward: ``K = 1``).

    Raises:
        PlanningError: some reward is neither certified nor converged after ``max_iter`` sweeps.
        ValueError: bad rewards or options.
    """
    tie_tol = check_float("tie_tol", tie_tol, low=0.0)
    tol = check_float("tol", tol, low=0.0, low_open=True)
    max_iter = check_int("max_iter", max_iter, minimum=1)
    S, A = model.n_states, model.n_actions
    R = check_reward("rewards", rewards, S).reshape(-1, S)
    K = R.shape[0]
    Rt = R.T.contiguous()
    if initial_values is None:
        Vt = Rt.clone()
    else:
        Vt = check_reward("initial_values", initial_values, S).reshape(-1, S).expand(K, S).T.contiguous()
    block = max(1, _CACHE_BYTES // (S * A * Rt.element_size()))
    parts = [_certify_block(model, Rt[:, i : i + block], Vt[:, i : i + block], tie_tol, tol, max_iter)
             for i in range(0, K, block)]
    optimal, V, err, sweeps, cert = (torch.cat(p, dim=1 if j == 1 else 0) for j, p in enumerate(zip(*parts)))
    return OptimalPolicies(optimal, V.T.contiguous(), err, sweeps, cert)
