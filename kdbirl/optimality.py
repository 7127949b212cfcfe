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

The sweeps are those of :func:`kdbirl.planning.value_iteration` (the same
products on the successor lists, cache-sized blocks of rewards) with the rows
in action-major order; a state whose set is decided is not looked at again,
and a reward whose sets are all decided leaves its block, so each reward pays
for its own sweeps. Results equal value iteration's greedy sets (tests in
``tests/test_optimality.py``); measured sweeps and time in ``docs/scale.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from kdbirl.envs.mdp import TabularMDP
from kdbirl.planning import _CACHE_BYTES, PlanningError, optimal_action_mask, q_from_values
from kdbirl.rewards import check_reward
from kdbirl.validate import check_float, check_int

_FIRST_CHECK = 8
"""Sweep of the first certification check. Later checks are scheduled from its margins (a
check costs several sweeps, so the loop checks when the bound should have shrunk enough)."""

_MIN_CHECK_GAP, _MAX_CHECK_GAP = 4, 64
"""The fewest and most sweeps between two checks."""

_CHECK_QUANTILE = 0.25
"""Checks are scheduled for when this share of a block's columns should be decidable."""

_RESIDUAL_EVERY = 4
"""Sweeps between two residual tests (the stop for rewards that cannot be certified)."""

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


def _action_major_backup(model: TabularMDP):
    """``V [S, n] -> B [A, S, n]``, ``B[a, s] = E[V(s') | s, a]``, cached on the model.

    The same products as :func:`kdbirl.planning._backup_operator` with the
    rows in action-major order, so the max over actions runs over the leading
    axis (contiguous blocks: about 1.5x faster per sweep than over the middle
    axis on Gridworld at ``l = 64``).
    """
    cached = getattr(model, "_action_major_backup", None)
    if cached is not None:
        return cached
    S, A = model.n_states, model.n_actions
    index = model.successors().index
    if index.shape[-1] == 1:
        rows = index[..., 0].T.reshape(A * S)

        def op(V: Tensor) -> Tensor:
            return V.index_select(0, rows).view(A, S, -1)
    else:
        matrix = model.transition_matrix(action_major=True, dense=S <= 256)  # dense: as the planner does

        def op(V: Tensor) -> Tensor:
            return (matrix @ V).view(A, S, -1)
    object.__setattr__(model, "_action_major_backup", op)
    return op


def _decide_states(raw: Tensor, bias: Tensor | None, classes: Tensor, gamma: float, slack: Tensor,
                   tie_tol: float) -> tuple[Tensor, Tensor, Tensor]:
    """``(optimal [U, A, n], decided [U, n], distance [n])`` for ``U`` states from one sweep's backups.

    ``Q(s, b) - Q(s, a) = gamma (B(s, b) - B(s, a))`` with ``B = P V`` (the
    rewards are state-only); against ``Q*`` each such gap is off by at most
    ``slack``, and by nothing between actions of one class. ``a`` is optimal
    iff the largest gap to an action outside its class is at most
    ``tie_tol``: certain when even the gap plus the slack is, impossible when
    the gap minus the slack exceeds it. A state is decided when all its
    actions are; ``distance`` is the slack below which a column's closest
    undecided action would be decided (``inf`` where all are).

    Args:
        raw: ``[U, A, n]`` ``B`` of the states.
        bias: ``[U, A]`` 0 or ``-inf`` (masked actions), or ``None``.
        classes: ``[U, A]`` :func:`action_classes` of the states.
        slack: ``[n]``.
    """
    U, A, n = raw.shape
    backed = raw if bias is None else raw + bias[:, :, None]
    best, best_action = backed.max(1)  # [U, n]
    cls = classes[:, :, None].expand(U, A, n)
    in_best = cls == classes.gather(1, best_action)[:, None, :]  # a is in the argmax's class
    second = torch.where(in_best, float("-inf"), backed).amax(1)  # best outside the argmax's class
    rival = torch.where(in_best, second[:, None, :], best[:, None, :])  # best outside a's own class
    own = raw.gather(1, cls)  # one value per class, so a class is decided as one
    margin = gamma * (rival - own)
    optimal = margin + slack <= tie_tol
    decided = optimal | (margin - slack > tie_tol)
    if bias is not None:
        allowed = torch.isfinite(bias)[:, :, None]
        optimal, decided = optimal & allowed, decided | ~allowed
    distance = torch.where(decided, float("inf"), (margin - tie_tol).abs()).amin(1).amin(0)
    return optimal, decided.all(1), distance


def _certify_block(model: TabularMDP, R: Tensor, V: Tensor, tie_tol: float, tol: float,
                   max_iter: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Certified value iteration on ``[S, n]`` columns; returns per column
    ``(optimal [n, S, A], V [S, n], error [n], sweeps [n], certified [n])``.

    A state's action set, once decided at a check, is a fact about ``Q*`` and
    is kept; later checks look only at the states still undecided.
    """
    S, A = model.n_states, model.n_actions
    n = R.shape[1]
    op, gamma = _action_major_backup(model), model.gamma
    c = gamma / (1 - gamma)
    classes = action_classes(model)
    bias = model.action_bias(R.dtype)
    bias3 = None if bias is None else bias.T[:, :, None].contiguous()  # [A, S, 1]
    out_opt = torch.zeros(n, S, A, dtype=torch.bool)
    out_V, out_err = torch.empty(S, n, dtype=R.dtype), torch.empty(n, dtype=R.dtype)
    out_sweeps, out_cert = torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.bool)
    active = torch.arange(n)
    R, V = R.contiguous(), V.contiguous()
    decided = torch.zeros(S, n, dtype=torch.bool)  # states whose sets are in out_opt
    bound = None  # (span, sup, scale) of the last sweep's change, when this sweep is checked
    next_check, last = _FIRST_CHECK, None  # last: (sweep, slack) of the previous check
    residual = float("inf")
    for it in range(1, max_iter + 1):
        raw = op(V)  # [A, S, n]
        V_new = torch.add(R, (raw if bias3 is None else raw + bias3).amax(0), alpha=gamma)
        done = converged = None
        if bound is not None:  # V* - V lies in c [min, max] of the previous change: certify V's policy
            span, sup, scale = bound
            slack = gamma * c * span + _ROUNDING * scale
            rows = (~decided).any(1).nonzero().squeeze(1)
            opt_u, dec_u, distance = _decide_states(raw.index_select(1, rows).transpose(0, 1),
                                                    None if bias is None else bias[rows],
                                                    classes[rows], gamma, slack, tie_tol)
            u, j = dec_u.nonzero(as_tuple=True)  # (state, column) pairs decided now
            out_opt[active[j], rows[u]] = opt_u[u, :, j]
            decided[rows[u], j] = True
            done = decided.all(0)
            if bool(done.any()):
                cols = active[done]
                out_V[:, cols], out_err[cols] = V[:, done], c * sup[done]
                out_sweeps[cols], out_cert[cols] = it, True
            next_check = it + _sweeps_to_next_check(slack[~done], distance[~done], gamma, it, last)
            last = (it, slack.max())
        check_next = it + 1 == next_check
        change = V_new - V if check_next or it % _RESIDUAL_EVERY == 0 else None
        if it % _RESIDUAL_EVERY == 0:  # the residual stop of value_iteration: decide as it does
            col_residual = change.abs().amax(0)
            residual = float(col_residual.max())
            converged = col_residual < tol
            if done is not None:
                converged &= ~done
            if bool(converged.any()):
                cols = active[converged]
                q = q_from_values(model, R[:, converged].T, V_new[:, converged].T)
                out_opt[cols] = optimal_action_mask(q, tol=tie_tol)
                out_V[:, cols], out_err[cols] = V_new[:, converged], c * col_residual[converged]
                out_sweeps[cols] = it
        if done is not None or converged is not None:
            keep = ~(done if converged is None else converged if done is None else done | converged)
            if not bool(keep.any()):
                return out_opt, out_V, out_err, out_sweeps, out_cert
            if not bool(keep.all()):
                active, R, V_new, decided = active[keep], R[:, keep].contiguous(), V_new[:, keep].contiguous(), decided[:, keep]
                change = None if change is None else change[:, keep]
        V = V_new
        bound = None
        if check_next:
            bound = (change.amax(0) - change.amin(0), change.abs().amax(0), V_new.abs().amax(0))
    raise PlanningError(f"value iteration did not converge in max_iter={max_iter} sweeps "
                        f"(residual {residual:.3e} >= tol {tol:.1e})")


def _sweeps_to_next_check(slack: Tensor, distance: Tensor, gamma: float, it: int,
                          last: tuple[int, Tensor] | None) -> int:
    """Sweeps until the slack should fall below the distance of some undecided column.

    The span of value iteration's change contracts by at least ``gamma`` per
    sweep (often faster: the rate seen since the previous check is used when it
    is faster); the margins move too, so this is a schedule, not a promise.
    """
    if slack.numel() == 0:
        return _MIN_CHECK_GAP
    rate = gamma
    if last is not None and it > last[0]:
        ratio = float((slack.max() / last[1]).clamp(min=1e-300))
        rate = min(gamma, max(ratio ** (1.0 / (it - last[0])), 1e-3))
    needed = (distance / slack).clamp(min=1e-300, max=1.0)
    # when about a quarter of the columns should be decidable (checking at the earliest
    # column's time checks a block of columns about once per sweep near the end)
    sweeps = float((needed.log() / math.log(rate)).quantile(_CHECK_QUANTILE))
    return int(min(max(float(_MIN_CHECK_GAP), math.ceil(sweeps)), _MAX_CHECK_GAP))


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
