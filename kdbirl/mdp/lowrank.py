"""Exact values of many policies that differ from one reference policy at a few states (Woodbury).

The metrics evaluate many policies on one model: the optimal policies of a
posterior's samples, each under its own reward while they are found and under
the true reward for the posterior EVD. On a stochastic model with a few hundred
states (ICU-Sepsis: 716 states, 85 successors per pair) neither general route of
:func:`kdbirl.mdp.planning.policy_evaluation` is cheap there: the sweeps grow as
``1 / (1 - gamma)``, and a sparse factorisation of each policy's system fills in
to nearly dense factors (``docs/evaluation.md``). But those policies are close to
each other: a posterior's sample policies differ from the policy of its mean at
16 (KD-BIRL) to 230 (AVRIL) of the 716 states.

So one reference policy ``pi_0`` is factored once, as the dense inverse
``G = (I - gamma P_0)^{-1}``, and a policy ``pi`` that differs from it at the
states ``D`` (``d = |D|``) is a rank-``d`` change of it:
``I - gamma P_pi = (I - gamma P_0) - gamma E_D Delta`` with ``Delta = P_pi[D] - P_0[D]``.
The Woodbury identity gives its values for rewards ``R``::

    X = G R,   (I_d - gamma Delta G[:, D]) z = Delta X,   V = X + gamma G[:, D] z.

Every product there is a gather from two tables built once per reference:
``H = P G`` over the allowed state-action pairs (so ``P_pi[D] G`` is rows of
``H``) and ``P_0 G = (G - I) / gamma``. A policy then costs a ``d x d`` dense
solve (``d^3 / 3`` multiply-adds) and gathers, and nothing grows with
``1 / (1 - gamma)``. The capacitance matrix ``I_d - gamma Delta G[:, D]`` is
nonsingular because ``I - gamma P_pi`` is (its determinant is ``det(I - gamma
P_pi) / det(I - gamma P_0)``).

Error: as the sparse direct solve (:mod:`kdbirl.mdp.direct`), certified a
posteriori from the residual ``R - (I - gamma P_pi) V`` against the model's own
transitions, ``||V^pi - V||_inf <= ||res||_inf / (1 - gamma)``; a column above
``tol`` gets a refinement step (the same formula applied to the residual).

Memory: ``G`` and ``H`` are dense, ``S^2`` and ``(allowed pairs) * S``
entries, so the route exists only where they fit (:func:`fits`:
:data:`MAX_STATES` states, :data:`MAX_TABLE_ENTRIES` entries of ``H``); larger
models keep the ``O(S A)`` routes of :mod:`kdbirl.mdp.planning`.

Size: the reference's tables, its two Woodbury steps, the residual certificate and the policy
iteration that uses them share their index tables and read best together; the metrics' use of
them is in :mod:`kdbirl.metrics.policy`.

References share work: a reference within :data:`DERIVE_SHARE` of the states of one already
factored on the model gets its ``G`` from that one's by the same identity applied to the whole
matrix, ``S^2 d`` work instead of the inverse's ``2 S^3``. The harness factors the truth's optimal
policy once per run (:func:`kdbirl.metrics.truth_returns`), so each method whose posterior mean's
policy is near the truth's derives its reference from it.

Threads: ``G`` is one ``torch.linalg.inv`` of one matrix and each policy (and each derived
reference) one ``torch.linalg.lu_factor`` of one ``d x d`` matrix; torch 2.13's thread bug is
in its *batched* LU (:mod:`kdbirl.threads`), which is never called here.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from kdbirl.mdp.checks import check_reward
from kdbirl.mdp.direct import DirectSolution
from kdbirl.mdp.model import TabularMDP
from kdbirl.mdp.optimality import OptimalPolicies, action_classes, optimal_policies
from kdbirl.mdp.planning import _check_policy
from kdbirl.mdp.sparse import policy_matrix, transitions_csr
from kdbirl.validate import as_tensor, check_float

MAX_STATES = 2048
"""Most states for the dense reference inverse (``S^2`` float64: 32 MiB at 2048)."""

MAX_TABLE_ENTRIES = 2**23
"""Most entries of ``H = P G`` (allowed pairs times states: 64 MiB of float64)."""

_ROUNDING = 64 * torch.finfo(torch.float64).eps
"""A residual below this times the size of its terms is rounding (as in :mod:`kdbirl.mdp.direct`)."""

_REFINEMENTS = 2
"""Refinement steps tried on a column whose residual bound is above ``tol``."""


def _allowed_pairs(model: TabularMDP) -> Tensor:
    """``[S, A]`` long: the row of each allowed pair in the compact table, ``-1`` where masked."""
    S, A = model.n_states, model.n_actions
    allowed = torch.ones(S, A, dtype=torch.bool) if model.action_mask is None else model.action_mask.bool()
    ids = torch.full((S, A), -1, dtype=torch.long)
    ids[allowed] = torch.arange(int(allowed.sum()))
    return ids


def _check_reference(model: TabularMDP, reference: Any) -> Tensor:
    """``reference`` as ``[S]`` long actions, each allowed in its state; one ``ValueError`` naming it."""
    S, A = model.n_states, model.n_actions
    r = as_tensor("reference", reference)
    if r.shape != (S,) or r.is_floating_point() or r.is_complex() or r.dtype == torch.bool:
        raise ValueError(f"reference: got shape {tuple(r.shape)} dtype {r.dtype}, expected [{S}] integer actions")
    r = r.long()
    if bool(((r < 0) | (r >= A)).any()):
        raise ValueError(f"reference: got actions outside [0, {A}), expected actions of the model")
    if model.action_mask is not None and not bool(model.action_mask[torch.arange(S), r].all()):
        raise ValueError("reference: takes a masked action, expected an allowed action in every state")
    return r.clone()


def _check_policies(model: TabularMDP, policies: Any) -> Tensor:
    """``policies`` as ``[K, S]`` long or ``[K, S, A]`` float64, on allowed actions only."""
    pol = as_tensor("policies", policies)
    if pol.dtype == torch.bool or pol.is_complex():
        raise ValueError(f"policies: got dtype {pol.dtype}, expected integer actions or probabilities")
    try:
        action, _, pi = _check_policy(model, pol)
    except ValueError as err:  # the planner's messages name "policy"
        raise ValueError("policies" + str(err)[len("policy"):]) from None
    mask = model.action_mask
    if pi is not None:
        if mask is not None and bool(((pi > 0) & ~mask).any()):
            raise ValueError("policies: put mass on a masked action, expected allowed actions only")
        return pi
    if mask is not None and not bool(mask.gather(1, action.T).all()):
        raise ValueError("policies: take a masked action, expected allowed actions only")
    return action


def fits(model: TabularMDP) -> bool:
    """Whether the dense tables of a reference fit (:data:`MAX_STATES`, :data:`MAX_TABLE_ENTRIES`)."""
    S = model.n_states
    if S > MAX_STATES:
        return False
    pairs = S * model.n_actions if model.action_mask is None else int(model.action_mask.sum())
    return pairs * S <= MAX_TABLE_ENTRIES


def _compact_rows(csr: Tensor, rows: Tensor):
    """The rows ``rows`` of a torch CSR ``csr`` as a SciPy CSR matrix."""
    import scipy.sparse as sp

    ours = sp.csr_matrix((csr.values().numpy(), csr.col_indices().numpy(), csr.crow_indices().numpy()),
                         shape=tuple(csr.shape))
    return ours[rows.numpy()]


@dataclass(frozen=True)
class _Tables:
    G: Tensor
    """``[S, S]`` ``(I - gamma P_0)^{-1}``."""
    GT: Tensor
    """``G`` transposed, contiguous (the corrections' product reads its rows)."""
    H: Tensor
    """``[pairs, S]`` ``P[pair] G`` for the allowed pairs (rows formed when first read)."""
    P: object
    """``[pairs, S]`` SciPy CSR: the allowed pairs' transition rows (``P X = H R`` for ``X = G R``)."""
    pair: Tensor
    """``[S, A]`` long row of ``H`` of each pair (``-1``: masked)."""


class ReferenceInverse:
    """One reference policy's dense inverse, and the exact values of policies near it.

    Build with :meth:`of` (cached on the model per reference policy). See the
    module docstring for the method and its error bound.
    """

    def __init__(self, model: TabularMDP, reference: Tensor, base: ReferenceInverse | None = None):
        """Factor the reference ``[S]`` (integer actions, allowed by the model's mask).

        With ``base`` (a factored inverse on the same model whose reference differs from this one
        at a few states ``D``), ``G`` is derived from it instead of inverted afresh: with
        ``Delta = P[D] - P_base[D]`` and ``K = I_d - gamma Delta G_base[:, D]``,
        ``G = G_base + gamma G_base[:, D] K^{-1} Delta G_base`` (Woodbury), ``S^2 d`` work where the
        inverse costs ``2 S^3``. Its rounding is the base's times the conditioning of ``K``; the
        values it gives are certified from their residuals against the model, as always.

        Raises:
            ValueError: a model the dense tables do not fit (:func:`fits`), a bad reference, or a
                ``base`` that is not a :class:`ReferenceInverse` of this model.
        """
        if base is not None and (not isinstance(base, ReferenceInverse) or base.model is not model):
            got = type(base).__name__ if not isinstance(base, ReferenceInverse) else "a ReferenceInverse of another model"
            raise ValueError(f"base: got {got}, expected a ReferenceInverse of this model or None")
        if not fits(model):
            raise ValueError(f"model: has {model.n_states} states and {model.n_actions} actions, expected at most "
                             f"{MAX_STATES} states and {MAX_TABLE_ENTRIES} allowed pairs times states")
        S = model.n_states
        self.model = model
        self.reference = _check_reference(model, reference)
        self.derived = base is not None
        if base is None:
            pair = _allowed_pairs(model)
            P = _compact_rows(transitions_csr(model), torch.nonzero(pair.reshape(-1) >= 0).squeeze(1))
            P0 = policy_matrix(model, self.reference[None]).to_dense()
            G = torch.linalg.inv(torch.eye(S, dtype=torch.float64) - model.gamma * P0).contiguous()
        else:
            pair, P, G = base._t.pair, base._t.P, base._derive(self.reference)
        self._t = _Tables(G, G.T.contiguous(), torch.empty(P.shape[0], S, dtype=torch.float64), P, pair)
        self._have = torch.zeros(P.shape[0], dtype=torch.bool)
        state, action = torch.nonzero(pair >= 0, as_tuple=True)  # pairs in row order, state-major
        self._pair_state, self._pair_action = state, action

    def _derive(self, reference: Tensor) -> Tensor:
        """``[S, S]`` the inverse of ``I - gamma P_reference`` by a Woodbury step from this one's ``G``."""
        G, gamma = self._t.G, self.model.gamma
        D = torch.nonzero(reference != self.reference).squeeze(1)
        if D.numel() == 0:
            return G.clone()
        p = self._t.pair[D, reference[D]]
        self._h_rows(p)
        # Delta G = P[D] G - P_base[D] G, with P_base G = (G - I) / gamma
        dG = self._t.H.index_select(0, p) - G.index_select(0, D) / gamma  # [d, S]
        dG[torch.arange(D.shape[0]), D] += 1.0 / gamma
        LU, pivots = torch.linalg.lu_factor(torch.eye(D.shape[0], dtype=torch.float64) - gamma * dG.index_select(1, D))
        Y = torch.linalg.lu_solve(LU, pivots, dG)  # [d, S]
        return torch.addmm(G, G.index_select(1, D), Y, alpha=gamma).contiguous()

    def backup(self, Vt: Tensor) -> Tensor:
        """``[pairs, K]`` ``P V`` on the allowed pairs for values ``Vt [S, K]`` (SciPy's CSR product)."""
        return torch.from_numpy(self._t.P @ Vt.numpy())

    def best_value(self, Bc: Tensor) -> Tensor:
        """``[S, K]`` the max of a backup ``Bc [pairs, K]`` over each state's pairs (:meth:`best`'s
        first part: the warm sweeps and the certificate need no action)."""
        where = self._pair_state[:, None].expand(-1, Bc.shape[1])
        return torch.full((self.model.n_states, Bc.shape[1]), float("-inf"), dtype=Bc.dtype).scatter_reduce_(
            0, where, Bc, "amax")

    def best(self, Bc: Tensor) -> tuple[Tensor, Tensor]:
        """``(max [S, K], first best action [S, K])`` of a backup ``Bc [pairs, K]`` over each state's pairs."""
        S, K = self.model.n_states, Bc.shape[1]
        where = self._pair_state[:, None].expand(-1, K)
        top = self.best_value(Bc)
        pairs = Bc.shape[0]
        at = torch.where(Bc == top.gather(0, where), torch.arange(pairs)[:, None], pairs)
        first = torch.full((S, K), pairs, dtype=torch.long).scatter_reduce_(0, where, at, "amin")
        return top, self._pair_action[first]

    def mix(self, policies: Tensor, Bc: Tensor) -> Tensor:
        """``[S, K]`` ``P_pi_k V[:, k]`` from the backup ``Bc = P V [pairs, K]`` (policies broadcast from 1)."""
        K = Bc.shape[1]
        pol = policies.expand(K, *policies.shape[1:]) if policies.shape[0] == 1 else policies
        S = self.model.n_states
        if not pol.is_floating_point():
            return Bc.gather(0, self._t.pair.gather(1, pol.T.long()))
        B = Bc[self._t.pair.clamp(min=0)]  # [S, A, K]; masked pairs carry no probability
        return (B * pol.permute(1, 2, 0)).sum(1)

    @classmethod
    def of(cls, model: TabularMDP, reference: Tensor) -> ReferenceInverse:
        """The (cached) :class:`ReferenceInverse` of ``reference [S]`` on ``model``.

        A new one whose reference differs from a cached factored one's at no more than
        :data:`DERIVE_SHARE` of the states is derived from it (``__init__``'s ``base``). The cache
        keeps the last two, and the last factored one besides (the truth's, which the harness
        factors once per run so that each method's posterior mean is derived from it).
        """
        cache = getattr(model, "_reference_inverses", None)
        if cache is None:
            cache = []
            object.__setattr__(model, "_reference_inverses", cache)
        reference = _check_reference(model, reference)
        for item in cache:
            if torch.equal(item.reference, reference):
                return item
        base, d = cls.nearest(model, reference)
        item = cls(model, reference, base if base is not None and d <= DERIVE_SHARE * model.n_states else None)
        cache.append(item)
        factored = [x for x in cache if not x.derived]
        keep = cache[-2:]
        if factored and factored[-1] not in keep:
            keep.insert(0, factored[-1])
        cache[:] = keep
        return item

    @staticmethod
    def nearest(model: TabularMDP, policy: Tensor) -> tuple[ReferenceInverse | None, int]:
        """``(inverse, d)``: of the factored (not derived) inverses cached on ``model`` by :meth:`of`,
        the one whose reference differs from the deterministic ``policy [S]`` at the fewest states
        ``d`` (``(None, S)`` if none)."""
        best: tuple[ReferenceInverse | None, int] = (None, model.n_states)
        for item in getattr(model, "_reference_inverses", None) or []:
            if item.derived:
                continue
            d = int((item.reference != policy).sum())
            if best[0] is None or d < best[1]:
                best = (item, d)
        return best

    @staticmethod
    def latest(model: TabularMDP) -> ReferenceInverse | None:
        """The last :class:`ReferenceInverse` built on ``model`` by :meth:`of`, or ``None``."""
        cache = getattr(model, "_reference_inverses", None)
        return cache[-1] if cache else None

    def _rows(self, policy: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(D [d], row [m], pairs [m], weights [m])`` of one policy ``[S]`` or ``[S, A]``: the states
        where it differs from the reference, and the (row of ``D``, pair, probability) entries its rows
        mix there (``row`` and ``weights`` ``None`` for an integer policy: one pair per state)."""
        S = self.model.n_states
        pair = self._t.pair
        if not policy.is_floating_point():
            D = torch.nonzero(policy != self.reference).squeeze(1)
            return D, None, pair[D, policy[D]], None  # one action per state: rows as they are
        D = torch.nonzero((policy != 0).sum(-1).ne(1) | (policy[torch.arange(S), self.reference] != 1.0)).squeeze(1)
        i, a = torch.nonzero(policy[D] != 0, as_tuple=True)
        p = pair[D[i], a]
        return D, i, p, policy[D[i], a].to(torch.float64)

    def _h_rows(self, pairs: Tensor) -> None:
        """Fill the rows ``pairs`` of ``H = P G`` not yet formed (a policy reads only the pairs it
        takes where it differs from the reference: KD-BIRL's posterior on ICU-Sepsis, a few hundred
        of 1100)."""
        have = self._have[pairs]
        if bool(have.all()):
            return
        missing = pairs[~have].unique()
        if missing.numel():
            self._t.H[missing] = torch.from_numpy(self._t.P[missing.numpy()] @ self._t.G.numpy())
            self._have[missing] = True

    def _correction(self, policy: Tensor, X: Tensor, R: Tensor, HR: Tensor,
                    rows_of: tuple[Tensor, Tensor, Tensor, Tensor] | None = None,
                    cols: Tensor | None = None) -> tuple | None:
        """``(D [d], z [d, c], factors)`` with ``V = X + gamma G[:, D] z`` the values of one policy for
        rewards ``R [S, c]``, given ``X = G R`` and ``HR = P X`` (Woodbury; ``rows_of``: its
        :meth:`_rows`, if the caller has them; ``cols``: the ``c`` columns of ``X``, ``R`` and ``HR``
        that are this policy's, if they hold more, so that only their rows ``D`` are copied);
        ``None`` where it is the reference."""
        D, i, p, w = self._rows(policy) if rows_of is None else rows_of
        if D.numel() == 0:
            return None
        G, H, gamma = self._t.G, self._t.H, self.model.gamma
        d, S = D.shape[0], G.shape[0]
        if rows_of is None:
            self._h_rows(p)
        # P_pi[D] G[:, D]: weighted rows of H; P_0[D] G[:, D] = (G[D, D] - I) / gamma
        rows = H.view(-1).index_select(0, (p[:, None] * S + D[None, :]).view(-1)).view(-1, d)  # [m, d]
        unit = w is None
        new = rows if unit else torch.zeros(d, d, dtype=torch.float64).index_add_(0, i, w[:, None] * rows)
        GDD = G.view(-1).index_select(0, (D[:, None] * S + D[None, :]).view(-1)).view(d, d)
        # the capacitance I - gamma Delta G[:, D] = I - gamma new + (G[D, D] - I) = G[D, D] - gamma new
        # Delta X = P_pi[D] X - P_0[D] X, with P X = HR and P_0 X = (X - R) / gamma
        HRp, XD, RD = HR[p], X[D], R[D]
        if cols is not None:
            HRp, XD, RD = HRp[:, cols], XD[:, cols], RD[:, cols]
        newX = HRp if unit else torch.zeros(d, HRp.shape[1], dtype=torch.float64).index_add_(0, i, w[:, None] * HRp)
        LU, pivots = torch.linalg.lu_factor(GDD - gamma * new)  # one matrix (never torch's batched LU)
        z = torch.linalg.lu_solve(LU, pivots, newX - (XD - RD) / gamma)
        return D, z, ((D, p, LU, pivots) if unit else None)

    def _update(self, state: tuple[Tensor, Tensor, Tensor, Tensor], old: Tensor, new: Tensor, V1: Tensor,
                B1: Tensor) -> Tensor:
        """``V2 [S, c]``: the values of policy ``new [S]`` from those of ``old`` (``V1 [S, c]``, their
        backup ``B1 = P V1 [pairs, c]``), where ``old`` was solved by :meth:`_correction` with
        ``state``: a second Woodbury step on the ``e`` states where they differ, reusing the first's
        factorisation. With ``M1 = I - gamma P_old`` and ``Delta' = P_new[E] - P_old[E]``,
        ``V2 = V1 + gamma W (I_e - gamma Delta' W)^{-1} Delta' V1`` with ``W = M1^{-1}[:, E]
        = G[:, E] + gamma G[:, D] Y``, ``Y = K^{-1} Delta G[:, E]`` (``K`` the first capacitance
        matrix); every product is a gather from ``H`` or ``G`` or a solve with ``K``'s factors:
        ``d^2 e`` work where a fresh solve costs ``d^3 / 3``."""
        D, p, LU, pivots = state
        G, H, gamma = self._t.G, self._t.H, self.model.gamma
        S = G.shape[0]
        E = torch.nonzero(new != old).squeeze(1)
        pe_new, pe_old = self._t.pair[E, new[E]], self._t.pair[E, old[E]]
        self._h_rows(torch.cat([pe_new, pe_old]))
        e = E.shape[0]
        dH = H.index_select(0, pe_new) - H.index_select(0, pe_old)  # [e, S] Delta' G
        # Delta G[:, E] for the first step's rows: H[p, E] - (G[D, E] - I[D, E]) / gamma
        first = H.view(-1).index_select(0, (p[:, None] * S + E[None, :]).view(-1)).view(-1, e)
        GDE = G.view(-1).index_select(0, (D[:, None] * S + E[None, :]).view(-1)).view(-1, e)
        Y = torch.linalg.lu_solve(LU, pivots, first - (GDE - (D[:, None] == E[None, :]).to(G.dtype)) / gamma)
        dW = dH.index_select(1, E) + gamma * (dH.index_select(1, D) @ Y)  # Delta' W [e, e]
        dV = B1.index_select(0, pe_new) - B1.index_select(0, pe_old)  # Delta' V1 [e, c]
        z = torch.linalg.solve(torch.eye(e, dtype=G.dtype) - gamma * dW, dV)
        GT = self._t.GT
        return V1 + gamma * (GT.index_select(0, E).T @ z + gamma * (GT.index_select(0, D).T @ (Y @ z)))

    def evaluate(self, policies: Tensor, rewards: Tensor, tol: float = 1e-10) -> DirectSolution:
        """Values ``[K, S]`` of ``K`` (policy, reward) columns, each certified to ``tol``.

        Args:
            policies: ``[Kp, S]`` integer or ``[Kp, S, A]`` probabilities, ``Kp`` 1 or ``K``.
            rewards: ``[Kr, S]`` float64 rewards, ``Kr`` 1 or ``K``.
            tol: the error each column should reach; a column still above it after
                :data:`_REFINEMENTS` steps (not observed) keeps its bound in the result.

        Returns:
            :class:`kdbirl.mdp.direct.DirectSolution` (values, residual bounds, rounding flags).
        """
        pol = _check_policies(self.model, policies)
        R = check_reward("rewards", rewards, self.model.n_states).reshape(-1, self.model.n_states)
        tol = check_float("tol", tol, low=0.0, low_open=True)
        if pol.shape[0] != R.shape[0] and 1 not in (pol.shape[0], R.shape[0]):
            raise ValueError(f"rewards: got {R.shape[0]} rewards for {pol.shape[0]} policies, expected 1 or as many")
        return self._evaluate(pol, R, tol)[0]

    def _evaluate(self, policies: Tensor, rewards: Tensor, tol: float, extra: Tensor | None = None,
                  pre: tuple[Tensor, Tensor] | None = None) -> tuple[DirectSolution, Tensor, Tensor | None, list]:
        """:meth:`evaluate`, ``[pairs, K]`` the backup ``P V`` of the values returned, with
        ``extra [S]`` (a second reward) each column's policy's values ``[S, K]`` under it too, from
        the same factorisation (not yet certified: see :func:`optimal_policies_near`), and each
        column's factorisation for :meth:`_update`."""
        S, gamma = self.model.n_states, self.model.gamma
        Kp, Kr = policies.shape[0], rewards.shape[0]
        K = max(Kp, Kr)
        Rt = rewards.reshape(Kr, S).to(torch.float64).T.contiguous()  # [S, Kr]
        V, Ve, states = self._solve_all(policies, Rt, K, extra, pre)
        R_full = Rt.expand(S, K) if Kr == 1 else Rt
        c = 1.0 / (1.0 - gamma)
        for step in range(_REFINEMENTS + 1):
            B = self.backup(V)  # [pairs, K]
            res = R_full - V + gamma * self.mix(policies, B)
            size = R_full.abs().amax(0) + (1.0 + gamma) * V.abs().amax(0)
            norm = res.abs().amax(0)
            bound, rounding = norm * c, norm <= _ROUNDING * size
            loose = torch.nonzero((bound > tol) & ~rounding).squeeze(1)
            if step == _REFINEMENTS or loose.numel() == 0:
                return DirectSolution(V.T.contiguous(), bound, rounding), B, Ve, states
            # V += (I - gamma P_pi)^{-1} res, by the same formula
            pol = policies if Kp == 1 else policies[loose]
            V[:, loose] += self._solve_all(pol, res[:, loose].contiguous(), loose.numel())[0]
        raise AssertionError("unreachable")

    def _solve_all(self, policies: Tensor, Rt: Tensor, K: int, extra: Tensor | None = None,
                   pre: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor | None, list]:
        """``([S, K], [S, K] or None)`` values of ``K`` columns (``policies`` and ``Rt [S, Kr]``
        broadcast, 1 or ``K``), and with ``extra [S]`` each column's policy's values under it; and
        per column the factorisation :meth:`_update` can continue from (``None`` if none).

        ``pre``: ``(G R, P G R)`` of ``Rt`` (and ``extra`` as its last column) when the caller has
        them. The corrections ``gamma G[:, D] z`` of all columns are one sparse-times-dense
        product (``z`` scattered), not one gather of ``G``'s columns per policy."""
        Kp, Kr = policies.shape[0], Rt.shape[1]
        if extra is not None:  # one more right-hand side, shared by every column
            Rt = torch.cat([Rt, extra.to(torch.float64).reshape(-1, 1)], 1)
        S, gamma = Rt.shape[0], self.model.gamma
        if pre is None:
            X = self._t.G @ Rt
            HR = torch.from_numpy(self._t.P @ X.numpy())
        else:
            X, HR = pre
        if Kp == 1:  # one policy: every column at once
            out = X.clone()
            fix = self._correction(policies[0], X, Rt, HR)
            if fix is not None:
                out += gamma * (self._t.GT.index_select(0, fix[0]).T @ fix[1])  # rows of G^T: a contiguous gather
            V = out[:, :Kr].expand(-1, K).contiguous()
            return V, None if extra is None else out[:, Kr:].expand(-1, K).contiguous(), [None] * K
        import scipy.sparse as sp

        width = 1 if extra is None else 2
        rows, cols, vals = [], [], []  # z as a sparse [K * width, S]: row k * width + j, right-hand side j of policy k
        states: list = [None] * K
        rows_of = [self._rows(policies[k]) for k in range(K)]
        self._h_rows(torch.cat([r[2] for r in rows_of]))  # every row of H the batch reads, in one product
        own = torch.arange(K) if Kr > 1 else torch.zeros(K, dtype=torch.long)  # each column's reward
        index = own[:, None] if extra is None else torch.stack([own, torch.full((K,), Kr)], 1)  # [K, width]
        base = X.index_select(1, index.reshape(-1))
        for k in range(K):
            fix = self._correction(policies[k], X, Rt, HR, rows_of[k], index[k])
            if fix is not None:
                D, z, states[k] = fix
                rows.append((k * width + torch.arange(width)).repeat(D.shape[0]))
                cols.append(D.repeat_interleave(width))
                vals.append(z.reshape(-1))
        if rows:
            Zt = sp.csr_matrix((torch.cat(vals).numpy(), (torch.cat(rows).numpy(), torch.cat(cols).numpy())),
                               shape=(K * width, S))
            base += gamma * torch.from_numpy(Zt @ self._t.GT.numpy()).T
        if extra is None:
            return base, None, states
        return base[:, 0::2].contiguous(), base[:, 1::2].contiguous(), states

DERIVE_SHARE = 0.25
"""A new reference differing from a factored one at no more than this share of the states is
derived from it (:meth:`ReferenceInverse.of`): at ``d = S / 4`` the Woodbury step costs about
``S^3 / 4`` multiply-adds against the inverse's ``2 S^3`` (ICU-Sepsis: KD-BIRL's and BIRL's
posterior means' policies differ from the truth's at 56 and 39 of 716 states, AVRIL's at 364)."""

_MAX_ROUNDS = 50
"""Policy-improvement rounds before the certification takes over from the last values."""

_WARM_SWEEPS = 4
"""Value-iteration sweeps from the reference's values before the first greedy policy: they take
it most of the way to the optimal one, so fewer columns need a second evaluation (ICU-Sepsis,
AVRIL's spread posterior: 100, 100, 80 and 5 columns re-evaluated in four rounds from the
reference's own greedy policy; 100, 40, 1 after four sweeps; ``docs/evaluation.md``)."""


@dataclass(frozen=True)
class NearOptimal:
    """What :func:`optimal_policies_near` found."""

    sets: OptimalPolicies
    """The certified optimal action sets (as :func:`kdbirl.mdp.optimality.optimal_policies`)."""
    policies: Tensor
    """``[K, S]`` long the optimal deterministic policy policy iteration ended with."""
    values: Tensor | None
    """``[K, S]`` each of those policies' values under ``evaluate`` (``None`` without), within ``tol``."""
    error_bound: Tensor | None
    """``[K]`` their certified error bounds (``None`` without ``evaluate``)."""
    same_moves: Tensor
    """``[K]`` bool: every optimal action of ``sets`` has the transition row of the policy's action
    in its state, so ``sets.policy`` has the same ``P_pi`` (and values) as ``policies``."""


def optimal_policies_near(model: TabularMDP, rewards: Tensor, start: Tensor, *, tie_tol: float = 1e-8,
                          tol: float = 1e-10, evaluate: Tensor | None = None) -> NearOptimal:
    """Certified optimal action sets of rewards ``[K, S]`` whose optimal policies are near ``start [S]``.

    Policy iteration with ``start`` (a posterior mean's optimal policy, for
    its samples) as the reference of exact evaluations (:class:`ReferenceInverse`):
    from the reference's values, :data:`_WARM_SWEEPS` value-iteration sweeps,
    their greedy policy, then rounds in which a column switches the states
    where another action gains more than twice its evaluation's error bound,
    until none does; its values are then those of an optimal policy, ``V*`` to
    that bound. From those values :func:`kdbirl.mdp.optimality.optimal_policies`
    certifies the sets at its first check (sweep 2), so the sets are exactly
    what that function gives from any start (its bounds hold from any start; a
    reward with a gap on the tie threshold falls back, as there, to the
    residual stop).

    Args:
        model, rewards, tie_tol, tol: as for :func:`kdbirl.mdp.optimality.optimal_policies`.
        start: ``[S]`` integer actions (allowed), the reference.
        evaluate: optional ``[S]`` reward under which each final policy's values are wanted
            (the posterior EVD's true reward): a second right-hand side of the same
            factorisations, certified to ``tol`` at the end.

    Returns:
        :class:`NearOptimal`.
    """
    R = check_reward("rewards", rewards, model.n_states).reshape(-1, model.n_states)
    tie_tol = check_float("tie_tol", tie_tol, low=0.0)
    tol = check_float("tol", tol, low=0.0, low_open=True)
    if evaluate is not None:
        evaluate = check_reward("evaluate", evaluate, model.n_states)
        if evaluate.ndim != 1:
            raise ValueError(f"evaluate: got shape {tuple(evaluate.shape)}, expected [{model.n_states}]")
    K, gamma = R.shape[0], model.gamma
    ref = ReferenceInverse.of(model, start)
    Rt = R.T.contiguous()
    both = Rt if evaluate is None else torch.cat([Rt, evaluate.reshape(-1, 1)], 1)
    X_all = ref._t.G @ both  # the reference's values (of every column, and under ``evaluate``)
    HR_all = torch.from_numpy(ref._t.P @ X_all.numpy())

    def pre(cols: Tensor) -> tuple[Tensor, Tensor]:
        take = cols if evaluate is None else torch.cat([cols, torch.tensor([K])])
        return X_all[:, take], HR_all[:, take]
    Vt = X_all[:, :K]
    for _ in range(_WARM_SWEEPS):
        Vt = Rt + gamma * ref.best_value(ref.backup(Vt))
    pol = ref.best(ref.backup(Vt))[1].T.contiguous()  # [K, S] greedy, allowed actions only
    sol, B, Ve, factors = ref._evaluate(pol, R, tol, evaluate, pre(torch.arange(K)))  # B [pairs, n]: P V
    V, bound = sol.values.clone(), sol.error_bound.clone()
    VE = None if Ve is None else Ve.T.contiguous()
    evaluations = torch.ones(K, dtype=torch.long)
    active = torch.arange(K)
    factors = dict(enumerate(factors))  # column -> its last solve's factorisation, while an update may use it
    for _ in range(_MAX_ROUNDS):
        current = ref.mix(pol[active], B)  # [S, n]
        best, arg = ref.best(B)
        scale = V[active].abs().amax(1) + R[active].abs().amax(1)
        switch = gamma * (best - current) > (2.0 * gamma * bound[active] + _ROUNDING * scale)[None]
        moved = switch.any(0)
        if not bool(moved.any()):
            break
        B_moved = B[:, moved]
        active = active[moved]
        old = pol[active].clone()
        pol[active] = torch.where(switch[:, moved], arg[:, moved], pol[active].T).T
        evaluations[active] += 1
        # columns whose last solve was a first Woodbury step: a second step from it (``_update``);
        # the others (and any update the residual does not certify) a fresh solve
        up = [j for j, k in enumerate(active.tolist()) if factors.get(k) is not None]
        fresh = torch.tensor([j for j in range(active.shape[0]) if j not in set(up)], dtype=torch.long)
        B_next = torch.empty(B.shape[0], active.shape[0], dtype=torch.float64)
        if up:
            cols = active[up]
            BE = None if VE is None else ref.backup(VE[cols].T.contiguous())
            Vu = torch.empty(model.n_states, len(up), dtype=torch.float64)
            VEu = None if VE is None else torch.empty_like(Vu)
            moved_pairs = ref._t.pair.gather(1, torch.cat([old[up], pol[cols]]).T)  # [S, 2u]: every row of H read
            ref._h_rows(moved_pairs[torch.cat([old[up] != pol[cols]] * 2).T])
            for i, (j, k) in enumerate(zip(up, cols.tolist())):
                if VE is None:
                    Vu[:, i] = ref._update(factors[k], old[j], pol[k], V[k][:, None], B_moved[:, j : j + 1])[:, 0]
                else:  # both right-hand sides in one step
                    both = ref._update(factors[k], old[j], pol[k], torch.stack([V[k], VE[k]], 1),
                                       torch.stack([B_moved[:, j], BE[:, i]], 1))
                    Vu[:, i], VEu[:, i] = both[:, 0], both[:, 1]
                factors[k] = None  # (a third step would need the second's factors)
            Bu = ref.backup(Vu)
            norm = (Rt[:, cols] - Vu + gamma * ref.mix(pol[cols], Bu)).abs().amax(0)
            size = Rt[:, cols].abs().amax(0) + (1.0 + gamma) * Vu.abs().amax(0)
            err = norm / (1.0 - gamma)
            ok = (err <= tol) | (norm <= _ROUNDING * size)
            V[cols], bound[cols] = Vu.T, err
            if VE is not None:
                VE[cols] = VEu.T
            B_next[:, up] = Bu
            if not bool(ok.all()):
                fresh = torch.cat([fresh, torch.tensor(up)[~ok]]).sort().values
        if fresh.numel():
            cols = active[fresh]
            sol, Bf, Ve, new_factors = ref._evaluate(pol[cols], R[cols], tol, evaluate, pre(cols))
            V[cols], bound[cols] = sol.values, sol.error_bound
            if VE is not None:
                VE[cols] = Ve.T
            B_next[:, fresh] = Bf
            factors.update(zip(cols.tolist(), new_factors))
        B = B_next
    sets = _certify(ref, R, V, tie_tol, tol, evaluations)
    classes = action_classes(model)  # [S, A] the first action with the same row
    own = classes.gather(1, pol.T).T  # [K, S] the class of each policy's action
    same = ~(sets.optimal_actions & (classes[None] != own[:, :, None])).any(-1).any(-1)
    if evaluate is None:
        return NearOptimal(sets, pol, None, None, same)
    # certify the values under ``evaluate``; a column above tol is evaluated again by itself
    r = evaluate.to(torch.float64).reshape(-1, 1)
    Vt = VE.T.contiguous()
    norm = (r - Vt + gamma * ref.mix(pol, ref.backup(Vt))).abs().amax(0)
    size = r.abs().amax() + (1.0 + gamma) * Vt.abs().amax(0)
    err = norm / (1.0 - gamma)
    loose = torch.nonzero((err > tol) & (norm > _ROUNDING * size)).squeeze(1)
    if loose.numel():
        again = ref.evaluate(pol[loose], evaluate[None], tol)
        VE[loose], err[loose] = again.values, again.error_bound
    return NearOptimal(sets, pol, VE, err, same)


_PRODUCT_ROUNDING = 1e-12
"""Relative allowance for the rounding of a backup ``P V`` and of ``T V - V`` (rows of up to a
few hundred terms: far above their ``n eps``)."""


def _certify(ref: ReferenceInverse, R: Tensor, V: Tensor, tie_tol: float, tol: float,
             evaluations: Tensor) -> OptimalPolicies:
    """The optimal action sets of rewards ``R [K, S]`` from values ``V [K, S]`` near ``V*``.

    ``||V* - V||_inf <= ||T V - V||_inf / (1 - gamma)`` (the Bellman operator
    contracts), so every backup ``P V`` is within that ``eps`` of ``P V*`` and
    every gap ``gamma (max_b B(s, b) - B(s, a))`` within ``2 gamma eps`` of the
    exact one: an action is decided when its gap is further than that from
    ``tie_tol`` (and the best one when ``tie_tol`` exceeds it). Columns with an
    undecided action go to :func:`kdbirl.mdp.optimality.optimal_policies` from
    these values (its bounds hold from any start), so the sets are exactly that
    function's in every case.
    """
    model = ref.model
    K, S = R.shape
    gamma = model.gamma
    Vt = V.T.contiguous()
    Bc = ref.backup(Vt)  # [pairs, K]
    top = ref.best_value(Bc)  # [S, K]
    scale = Vt.abs().amax(0).clamp(min=1.0)
    eps = ((R.T + gamma * top - Vt).abs().amax(0) + _PRODUCT_ROUNDING * scale) / (1.0 - gamma)
    slack = 2.0 * gamma * eps + _PRODUCT_ROUNDING * scale  # [K]
    gap = gamma * (top.index_select(0, ref._pair_state) - Bc)  # [pairs, K], >= 0
    undecided = ((gap - tie_tol).abs() <= slack).any(0) | (slack >= tie_tol)
    optimal = torch.zeros(K, S, model.n_actions, dtype=torch.bool)
    optimal[:, ref._pair_state, ref._pair_action] = (gap <= tie_tol).T
    sets = OptimalPolicies(optimal, V.clone(), eps, torch.full((K,), _WARM_SWEEPS, dtype=torch.long),
                           torch.ones(K, dtype=torch.bool), evaluations.clone())
    if not bool(undecided.any()):
        return sets
    cols = torch.nonzero(undecided).squeeze(1)
    rest = optimal_policies(model, R[cols], tie_tol=tie_tol, tol=tol, initial_values=V[cols], first_check=2)
    for name in ("optimal_actions", "values", "value_error", "sweeps", "certified"):
        getattr(sets, name)[cols] = getattr(rest, name)
    return sets

__all__ = ["DERIVE_SHARE", "MAX_STATES", "MAX_TABLE_ENTRIES", "NearOptimal", "ReferenceInverse", "fits", "optimal_policies_near"]
