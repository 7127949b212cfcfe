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

The sweeps are those of :func:`kdbirl.mdp.planning.value_iteration` (the same
products on the successor lists, cache-sized blocks of rewards) with the rows
in action-major order; a state whose set is decided is not looked at again,
and a reward whose sets are all decided leaves its block, so each reward pays
for its own sweeps. On a deterministic model (one successor per pair) the
iterate also jumps, every few sweeps, to the exact value of its greedy
policy (doubling, :func:`kdbirl.mdp.planning.policy_evaluation`'s route), as in
policy iteration: value iteration needs about as many sweeps as the reward's
information takes to cross the state space, the jumps cut that to a few
dozen. Results equal value iteration's greedy sets (tests in
``tests/test_optimality.py``); measured sweeps and time in ``docs/scale.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from kdbirl.mdp.model import TabularMDP
from kdbirl.mdp.planning import PlanningError, _evaluate_paths, optimal_action_mask, q_from_values, sweep_cap
from kdbirl.mdp.checks import check_reward
from kdbirl.mdp.sparse import csr_product, keep_rows
from kdbirl.validate import check_float, check_int

_BLOCK_BYTES = 2 * 2**20
"""Rewards are certified in blocks whose ``[A, S, n]`` backups take at most this many bytes
(the per-core L2 cache of the CI machine): measured on Gridworld (``docs/scale.md``), smaller
blocks pay Python's per-sweep overhead, larger ones wait on memory. The sets do not depend on
the block (each column's decisions are its own)."""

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
    evaluations: Tensor
    """``[K]`` long exact evaluations of a greedy policy that replaced the iterate
    (deterministic models; 0 on stochastic ones)."""

    @property
    def policy(self) -> Tensor:
        """``[K, S, A]`` float64 uniform over the optimal actions (the optimal agent)."""
        mask = self.optimal_actions.to(torch.float64)
        return mask / mask.sum(-1, keepdim=True)

    @property
    def first_action(self) -> Tensor:
        """``[K, S]`` long the first optimal action (:func:`kdbirl.mdp.planning.deterministic_greedy`'s choice)."""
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

    The same products as :func:`kdbirl.mdp.planning._backup_operator` with the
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
        if model.action_mask is not None:
            # only the rows a check or a sweep reads: the allowed pairs and each class's representative
            # (ICU-Sepsis restricted: 95 thousand of 1.5 million entries; the rows kept are unchanged)
            tables = _class_tables(model)
            keep = (tables.allowed | torch.isfinite(tables.class_bias)).reshape(A * S)
            matrix = matrix * keep[:, None].to(matrix.dtype) if S <= 256 else keep_rows(matrix, keep)
        product = (lambda V: matrix @ V) if S <= 256 else csr_product(matrix)

        def op(V: Tensor) -> Tensor:
            return product(V).view(A, S, -1)
    object.__setattr__(model, "_action_major_backup", op)
    return op


@dataclass(frozen=True)
class _ClassTables:
    """Per-model tables of :func:`_decide_pairs`, action-major (cached on the model)."""

    representative: Tensor | None
    """``[A, S]`` long :func:`action_classes` (``None`` when every action is its own class)."""
    class_bias: Tensor
    """``[A, S]`` float64: 0 at the first action of each class with an allowed member, ``-inf``
    elsewhere, so a maximum over ``B + class_bias`` sees every allowed class once."""
    allowed: Tensor | None
    """``[A, S]`` bool the model's action mask (``None``: all allowed)."""


def _class_tables(model: TabularMDP) -> _ClassTables:
    """The model's :class:`_ClassTables` (built once, cached on the model)."""
    cached = getattr(model, "_class_tables", None)
    if cached is not None:
        return cached
    classes = action_classes(model)  # [S, A]
    S, A = classes.shape
    own = torch.arange(A)
    mask = model.action_mask
    members = torch.ones(S, A, dtype=torch.long) if mask is None else mask.long()
    allowed_class = torch.zeros(S, A, dtype=torch.long).scatter_add_(1, classes, members) > 0  # [s, c]: c has one
    first = (classes == own) & allowed_class
    bias = torch.zeros(S, A, dtype=torch.float64).masked_fill_(~first, float("-inf"))
    identity = bool((classes == own).all())
    tables = _ClassTables(None if identity else classes.T.contiguous(), bias.T.contiguous(),
                          None if mask is None else mask.bool().T.contiguous())
    object.__setattr__(model, "_class_tables", tables)
    return tables


_BIG = 1e300
"""A finite stand-in for infinity where a product with a 0/1 mask must stay a number."""


def _decide_pairs(raw: Tensor, class_bias: Tensor, representative: Tensor | None, allowed: Tensor | None,
                  gamma: float, slack: Tensor, tie_tol: float) -> tuple[Tensor, Tensor, Tensor]:
    """``(optimal [A, *P], decided [*P], distance [*P])`` for (state, column) pairs ``P``: a list
    ``[P]``, or every pair ``[S, n]``, with the tables broadcasting against ``raw``.

    ``Q(s, b) - Q(s, a) = gamma (B(s, b) - B(s, a))`` with ``B = P V`` (the
    rewards are state-only); against ``Q*`` each such gap is off by at most
    ``slack``, and by nothing between actions of one class. ``a`` is optimal
    iff the largest gap to an action outside its class is at most
    ``tie_tol``: certain when even the gap plus the slack is, impossible when
    the gap minus the slack exceeds it. With ``best`` and ``second`` the two
    largest class values (a tie between classes makes them equal), that gap is
    ``gamma (best - B(a))`` for an action below the best and ``-gamma (best -
    second)`` for one of the best class. A pair is decided when all its
    actions are; ``distance`` is the slack below which its closest undecided
    action would be decided (huge where all are).

    Only element-wise arithmetic and maxima on contiguous rows: ``torch.where``
    and ``topk`` are several times slower per element on CPU, and checks are
    most of the certification's cost (``docs/scale.md``).

    Args:
        raw: ``[A, *P]`` ``B`` of the pairs.
        class_bias, representative, allowed: the pairs' :class:`_ClassTables` entries.
        slack: the bound of each pair's column.
    """
    A = raw.shape[0]
    x = raw + class_bias  # every allowed class once, others -inf
    best, second = x[0], torch.full_like(x[0], float("-inf"))
    for a in range(1, A):  # the two largest, with multiplicity
        second = torch.maximum(second, torch.minimum(best, x[a]))
        best = torch.maximum(best, x[a])
    own = raw if representative is None else raw.gather(0, representative)
    gap = (best - own).mul_(gamma)  # >= 0 for allowed actions; 0 exactly for the best class
    lead = (best - second).clamp_(max=_BIG).mul_(gamma)  # the best class's lead over the next
    top_optimal = slack - lead <= tie_tol  # the best class is optimal (and then decided)
    top = gap == 0
    optimal = (gap + slack <= tie_tol) | (top & top_optimal)
    decided = optimal | (gap - slack > tie_tol)
    if allowed is not None:
        optimal, decided = optimal & allowed, decided | ~allowed
    far = (decided | top).to(gap.dtype).mul_(_BIG)  # (a bool times a float is float32: 1e300 -> inf)
    distance = torch.minimum((gap - tie_tol).abs_().add_(far).amin(0),
                             top_optimal.to(gap.dtype).mul_(_BIG).add_(lead + tie_tol))
    return optimal, decided.all(0), distance


def _check(raw: Tensor, decided: Tensor, tables: _ClassTables, gamma: float, slack: Tensor,
           tie_tol: float, columns: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """:func:`_decide_pairs` on the undecided pairs of ``raw [A, S, n]`` (of the ``columns [n]``
    bool only, if given): ``(optimal [A, P], decided [P], distance [P], state [P], column [P])``.

    While most pairs are undecided the whole array is checked in place
    (gathering pairs along a later axis costs several times an add per
    element); later only the undecided pairs are gathered.
    """
    A, S, n = raw.shape
    undecided = ~decided if columns is None else ~decided & columns
    s_u, j_u = undecided.nonzero(as_tuple=True)
    rep, allowed = tables.representative, tables.allowed
    if 2 * s_u.shape[0] > S * n:
        opt, dec, dist = _decide_pairs(raw, tables.class_bias[:, :, None],
                                       None if rep is None else rep[:, :, None].expand(A, S, n),
                                       None if allowed is None else allowed[:, :, None], gamma, slack, tie_tol)
        return opt[:, s_u, j_u], dec[s_u, j_u], dist[s_u, j_u], s_u, j_u
    flat = s_u * n + j_u
    opt, dec, dist = _decide_pairs(raw.view(A, -1).index_select(1, flat), tables.class_bias.index_select(1, s_u),
                                   None if rep is None else rep.index_select(1, s_u),
                                   None if allowed is None else allowed.index_select(1, s_u), gamma,
                                   slack.index_select(0, j_u), tie_tol)
    return opt, dec, dist, s_u, j_u


def _greedy_successors(model: TabularMDP) -> Tensor | None:
    """``[S, A]`` long the one successor of every pair on a deterministic model, else ``None``."""
    index = model.successors().index
    return index[..., 0] if index.shape[-1] == 1 else None


_PROBE_EVERY = 8
"""Sweeps between two looks at the greedy policies on a deterministic model (a look costs
about two sweeps; a jump, about ten)."""


def _certify_block(model: TabularMDP, R: Tensor, V: Tensor, tie_tol: float, tol: float, max_iter: int,
                   jumps: bool = True, first_check: int = _FIRST_CHECK) -> tuple[Tensor, ...]:
    """Certified value iteration on ``[S, n]`` columns; returns per column
    ``(optimal [n, S, A], V [S, n], error [n], sweeps [n], certified [n], evaluations [n])``.

    A state's action set, once decided at a check, is a fact about ``Q*`` and
    is kept; later checks look only at the states still undecided. Checks
    follow a schedule from the margins, or, on a deterministic model with
    ``jumps``, the greedy policies (see :func:`optimal_policies`).
    """
    S, A = model.n_states, model.n_actions
    n = R.shape[1]
    op, gamma = _action_major_backup(model), model.gamma
    c = gamma / (1 - gamma)
    tables = _class_tables(model)
    bias = model.action_bias(R.dtype)
    bias3 = None if bias is None else bias.T[:, :, None].contiguous()  # [A, S, 1]
    succ = _greedy_successors(model) if jumps else None
    out_opt = torch.zeros(n, S, A, dtype=torch.bool)
    out_V, out_err = torch.empty(S, n, dtype=R.dtype), torch.empty(n, dtype=R.dtype)
    out_sweeps, out_cert = torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.bool)
    out_evals = torch.zeros(n, dtype=torch.long)
    evals = torch.zeros(n, dtype=torch.long)  # jumps of the active columns
    active = torch.arange(n)
    R, V = R.contiguous(), V.contiguous()
    decided = torch.zeros(S, n, dtype=torch.bool)  # states whose sets are in out_opt
    previous = jumped_to = None  # [S, n] the greedy actions at the last look, and at each column's last jump
    has_jumped = torch.zeros(n, dtype=torch.bool)
    bound = None  # (span, sup, scale) of the last sweep's change, when this sweep may be checked
    next_check, last = (_PROBE_EVERY if succ is not None else first_check), None  # last: (sweep, slack)
    pending = None  # [n] columns whose residual fell below tol: checked once more, then decided by it
    residual = float("inf")
    for it in range(1, max_iter + 1):
        raw = op(V)  # [A, S, n]
        backed = raw if bias3 is None else raw + bias3
        greedy = confirmed = None
        look = succ is not None and it == next_check
        if look:  # the greedy actions, for jumps
            best, greedy = backed.max(0)  # the first best action
            confirmed = has_jumped & (greedy == jumped_to).all(0) if jumped_to is not None else has_jumped
        else:
            best = backed.amax(0)  # (about 10x faster than max with indices)
        V_new = torch.add(R, best, alpha=gamma)
        finished = None  # [n] columns whose sets are final after this sweep
        check = bound is not None and (succ is None or pending is not None or bool(confirmed.any()))
        if check:  # V* - V lies in c [min, max] of the previous change: certify V's policy
            span, sup, scale = bound
            slack = gamma * c * span + _ROUNDING * scale
            wanted = None if succ is None else (confirmed if pending is None else
                                                 pending if confirmed is None else confirmed | pending)
            opt_u, dec_u, dist_u, s_u, j_u = _check(raw, decided, tables, gamma, slack, tie_tol, wanted)
            now = dec_u.nonzero().squeeze(1)  # the pairs decided now
            out_opt[active[j_u[now]], s_u[now]] = opt_u[:, now].T
            decided[s_u[now], j_u[now]] = True
            finished = decided.all(0)
            if bool(finished.any()):
                cols = active[finished]
                out_V[:, cols], out_err[cols] = V[:, finished], c * sup[finished]
                out_sweeps[cols], out_cert[cols], out_evals[cols] = it, True, evals[finished]
            if pending is not None:  # converged, and still undecided with the residual's bound: decide as
                fallback = pending & ~finished  # value iteration does, from the converged iterate
                if bool(fallback.any()):
                    cols = active[fallback]
                    q = q_from_values(model, R[:, fallback].T, V[:, fallback].T)
                    out_opt[cols] = optimal_action_mask(q, tol=tie_tol)
                    out_V[:, cols], out_err[cols] = V[:, fallback], c * sup[fallback]
                    out_sweeps[cols], out_evals[cols] = it - 1, evals[fallback]
                    finished |= fallback
                pending = None
            if succ is None:
                distance = torch.full((decided.shape[1],), _BIG, dtype=R.dtype).scatter_reduce_(0, j_u, dist_u, "amin")
                unfinished = ~finished
                next_check = it + _sweeps_to_next_check(slack[unfinished], distance[unfinished], gamma, it, last)
                last = (it, slack.max())
        if look:
            next_check = it + _PROBE_EVERY
        check_next = it + 1 == next_check
        change = V_new - V if check_next or it % _RESIDUAL_EVERY == 0 else None
        if it % _RESIDUAL_EVERY == 0:  # value iteration's residual stop, for gaps too close to tie_tol
            col_residual = change.abs().amax(0)
            residual = float(col_residual.max())
            converged = col_residual < tol
            if finished is not None:
                converged &= ~finished
            if bool(converged.any()):
                pending, next_check, check_next = converged, it + 1, True  # check V_new once first
        if finished is not None:
            keep = ~finished
            if not bool(keep.any()):
                return out_opt, out_V, out_err, out_sweeps, out_cert, out_evals
            if not bool(keep.all()):
                active, R, V_new, decided = active[keep], R[:, keep].contiguous(), V_new[:, keep].contiguous(), decided[:, keep]
                evals, has_jumped = evals[keep], has_jumped[keep]
                change = None if change is None else change[:, keep]
                pending = None if pending is None else pending[keep]
                greedy, confirmed = (None, None) if greedy is None else (greedy[:, keep], confirmed[keep])
                previous = None if previous is None else previous[:, keep]
                jumped_to = None if jumped_to is None else jumped_to[:, keep]
        V = V_new
        bound = None
        if look:
            # a column whose greedy policy held since the last look, and is not the one of its
            # last jump, jumps to that policy's exact values
            jump = ~confirmed if previous is None else ~confirmed & (greedy == previous).all(0)
            if pending is None and bool(jump.any()):
                V = _jump(gamma, succ, greedy, R, V, jump)
                jumped_to = greedy if jumped_to is None else torch.where(jump, greedy, jumped_to)
                has_jumped = has_jumped | jump
                evals = evals + jump
                next_check, check_next = it + 2, False  # bound the next sweep's change, look after it
            previous = greedy
        if check_next:
            bound = (change.amax(0) - change.amin(0), change.abs().amax(0), V.abs().amax(0))
    raise PlanningError(f"value iteration did not converge in max_iter={max_iter} sweeps "
                        f"(residual {residual:.3e} >= tol {tol:.1e})")


def _jump(gamma: float, succ: Tensor, greedy: Tensor, R: Tensor, V: Tensor, jump: Tensor) -> Tensor:
    """``V [S, n]`` with the columns ``jump`` replaced by the exact values of their greedy policies.

    Args:
        succ: ``[S, A]`` the model's one successor per pair.
        greedy: ``[S, n]`` long each column's greedy action per state.
        jump: ``[n]`` bool.
    """
    cols = jump.nonzero().squeeze(1)
    nxt = succ.gather(1, greedy.index_select(1, cols)).T.contiguous()  # [j, S]: gathers within rows, 2x faster
    V = V.clone()
    V[:, cols] = _evaluate_paths(gamma, nxt, R.index_select(1, cols).T.contiguous(), 0.0).T
    return V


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
    if last is not None and it > last[0] and float(last[1]) > 0:
        ratio = float((slack.max() / last[1]).clamp(min=1e-300))
        rate = min(gamma, max(ratio ** (1.0 / (it - last[0])), 1e-3))
    needed = (distance / slack.clamp(min=1e-300)).clamp(min=1e-300, max=1.0)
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
    max_iter: int | None = None,
    initial_values: Tensor | None = None,
    policy_jumps: bool = True,
    first_check: int | None = None,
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
    below ``tol`` (value iteration's stop) and one more check fails, and its
    sets are then taken from that iterate's ``Q``, as
    :func:`kdbirl.mdp.planning.greedy_policy` of :func:`~kdbirl.mdp.planning.value_iteration`
    does (``certified`` is False).

    Jumps (``policy_jumps``, deterministic models only): every 8 sweeps each
    reward's greedy policy is looked at; if it held since the last look and
    is not the policy of the reward's last jump, the iterate is replaced by
    that policy's exact value (doubling). The bounds hold from any iterate,
    so certified sets are unchanged; after a jump the next sweep's change
    bounds the error, and when the jumped policy is still greedy two sweeps
    later it is checked (if the policy is optimal its value is ``V*`` to
    rounding and nearly every state is decided at once). From the first jump
    on each jump is an improvement (``T V >= V`` holds for a policy's value
    and is kept by sweeps, so the greedy policy's value is at least ``T V``).
    Only uncertified rewards can differ from ``policy_jumps=False``: their
    sets come from a different converged iterate.

    Args:
        model: the tabular model.
        rewards: ``[K, S]`` or ``[S]`` state rewards.
        tie_tol: actions within this of the best ``Q*`` are optimal (ties).
        tol: residual stop for rewards that cannot be certified.
        max_iter: sweep cap; default 10000, or enough for ``gamma`` near 1
            (:func:`kdbirl.mdp.planning.sweep_cap`).
        initial_values: optional ``[K, S]`` (or ``[S]``) start; the bounds hold from any start.
        policy_jumps: jump to greedy policies' exact values on deterministic models.
        first_check: sweep of the first check on a stochastic model (``>= 2``, default 8); sets do not depend on it.

    Returns:
        :class:`OptimalPolicies` (batched even for one ``[S]`` reward: ``K = 1``).

    Raises:
        PlanningError: some reward is neither certified nor converged after ``max_iter`` sweeps.
        ValueError: bad rewards or options.
    """
    tie_tol = check_float("tie_tol", tie_tol, low=0.0)
    tol = check_float("tol", tol, low=0.0, low_open=True)
    first_check = check_int("first_check", _FIRST_CHECK if first_check is None else first_check, minimum=2)
    S, A = model.n_states, model.n_actions
    R = check_reward("rewards", rewards, S).reshape(-1, S)
    max_iter = sweep_cap(max_iter, model.gamma, tol, R, *(() if initial_values is None else (initial_values,)),
                         minimum=10_000)
    K = R.shape[0]
    Rt = R.T.contiguous()
    if initial_values is None:
        Vt = Rt.clone()
    else:
        Vt = check_reward("initial_values", initial_values, S).reshape(-1, S).expand(K, S).T.contiguous()
    block = max(1, _BLOCK_BYTES // (S * A * Rt.element_size()))
    parts = [_certify_block(model, Rt[:, i : i + block], Vt[:, i : i + block], tie_tol, tol, max_iter,
                            jumps=bool(policy_jumps), first_check=first_check)
             for i in range(0, K, block)]
    optimal, V, err, sweeps, cert, evals = (torch.cat(p, dim=1 if j == 1 else 0) for j, p in enumerate(zip(*parts)))
    return OptimalPolicies(optimal, V.T.contiguous(), err, sweeps, cert, evals)
