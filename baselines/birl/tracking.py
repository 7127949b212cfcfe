"""Policy tracking for PolicyWalk: ``Q*`` of a proposal without solving the MDP.

Ramachandran and Amir's observation: a one-coordinate move of the reward
rarely changes the optimal policy. Keep the current deterministic policy
``pi``; the action values of ``pi`` are linear in the reward,

    Q^pi = B_pi R,    B_pi = E + gamma P (I - gamma P_pi)^{-1}      ([S*A, S])

(``E`` copies ``R(s)`` to every action of ``s``, ``P`` is the ``[S*A, S]``
transition matrix), and for a reward linear in its parameters,
``R = F theta`` with ``F [S, d]``, ``Q^pi = (B_pi F) theta``. A move of
``theta_k`` by ``step`` changes ``Q^pi`` by ``step * (B_pi F)[:, k]``: an
``O(S A)`` update. If ``pi`` is still greedy for the new ``Q^pi`` (within a
tolerance), ``Q^pi`` is ``Q*`` of the proposal. Otherwise policy iteration,
warm-started from ``pi``, re-plans (:func:`track_optimal_q`). Two trackers:

- :class:`StateRewardTracker` (one reward per state, ``F = I``): keeps
  ``M_pi = (I - gamma P_pi)^{-1}``; a move's direction is a column of it, and
  when ``k`` states change action ``P_pi`` changes in ``k`` rows, so ``M_pi``
  changes by a rank-``k`` term (Woodbury): ``O(S^2 k)`` instead of ``O(S^3)``.
- :class:`FeatureRewardTracker` (``d << S`` features): keeps only
  ``B_pi F [S*A, d]``; a new policy costs one ``d``-column solve. Its policy
  changes are collective (a move of a weight turns many states at once), and
  the few policies a chain visits are cached (:class:`TrackerCache`).

:func:`kdbirl.planning.policy_iteration` is the general batched planner (torch) the sampler
uses for its first policy; it belongs in :mod:`kdbirl.planning`.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch
from torch import Tensor

from kdbirl.envs.mdp import TabularMDP
from kdbirl.planning import PlanningError
from kdbirl.rewards import FeatureReward, NonparametricReward, RewardFamily


def reward_jacobian(family: RewardFamily) -> Tensor | None:
    """``F [S, d]`` with ``R = theta @ F.T`` for the family, ``None`` for identity.

    Raises:
        ValueError: the family is not linear in its parameters (the tracked
            mode needs it; the naive mode does not).
    """
    if isinstance(family, NonparametricReward):
        return None
    if isinstance(family, FeatureReward):
        return family.features.to(torch.float64)
    basis = torch.eye(family.dim, dtype=torch.float64)
    F = (family.rewards(basis) - family.rewards(torch.zeros(1, family.dim, dtype=torch.float64))).T
    probe = family.sample_prior(4, generator=torch.Generator().manual_seed(0))
    if not torch.allclose(family.rewards(probe), probe @ F.T, atol=1e-10, rtol=1e-10):
        raise ValueError(
            f"family: {type(family).__name__} is not linear in its parameters; "
            "mode 'tracked' needs R = theta @ F.T, use mode 'naive'"
        )
    return F


def _add_product(base: np.ndarray, left: np.ndarray, right: np.ndarray, scale: float) -> np.ndarray:
    """``base + scale * left @ right`` as a new array, by torch's ``addmm``: NumPy's BLAS
    call is several times slower for the thin ``[n, 1] @ [1, m]`` products of a rank-one update."""
    return torch.addmm(torch.from_numpy(base), torch.from_numpy(left), torch.from_numpy(right), alpha=scale).numpy()


class PolicyTracker:
    """The linear map from reward parameters to ``Q^pi`` for one deterministic policy.

    Immutable in use: :meth:`switched` returns a new tracker, so a rejected
    proposal simply drops it. NumPy float64 for the per-step work (small
    arrays, where NumPy's call overhead is a fraction of torch's); torch for
    the dense linear algebra of a new policy.

    Attributes:
        n_states, n_actions: ``S`` and ``A``.
        policy: ``[S]`` int64 the policy ``pi``.
        policy_index: ``[S]`` int64 positions of ``(s, pi(s))`` in ``[S * A]``.
        solves: ``O(S^3)`` factorisations done to reach this tracker.
    """

    def __init__(self, model: TabularMDP, policy: np.ndarray) -> None:
        index, prob = model.successors()
        self._index = index.numpy().astype(np.int64)  # [S, A, k]
        self._prob = prob.to(torch.float64).numpy()  # [S, A, k]
        self.n_states, self.n_actions = self._index.shape[0], self._index.shape[1]
        self._index_flat = self._index.reshape(-1)
        self._prob_flat = self._prob.reshape(-1)
        self._gamma = float(model.gamma)
        self._rebuild(np.asarray(policy, dtype=np.int64))
        self.solves = 1

    def _rebuild(self, policy: np.ndarray) -> None:
        """Set ``policy`` and everything derived from it by a fresh solve."""
        raise NotImplementedError

    def _system(self, policy: np.ndarray) -> Tensor:
        """``I - gamma P_pi``, ``[S, S]``."""
        S = self.n_states
        rows = np.arange(S)
        P_pi = np.zeros((S, S))
        np.add.at(P_pi, (rows[:, None], self._index[rows, policy]), self._prob[rows, policy])
        return torch.from_numpy(np.eye(S) - self._gamma * P_pi)

    def _expected(self, Y: np.ndarray) -> np.ndarray:
        """``P Y``: ``E[Y(s') | s, a]`` for ``Y [S]`` or ``[S, m]``, as ``[S * A]`` or ``[S * A, m]``."""
        g = Y[self._index_flat].reshape(self._index.shape + Y.shape[1:])
        p = self._prob.reshape(self._prob.shape + (1,) * (Y.ndim - 1))
        return (g * p).sum(2).reshape((-1,) + Y.shape[1:])

    def _set_policy(self, policy: np.ndarray) -> None:
        self.policy = policy
        self.policy_index = np.arange(self.n_states) * self.n_actions + policy  # [S] into [S * A]

    def _copy(self) -> PolicyTracker:
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        return new

    def is_greedy(self, q_values: np.ndarray, tol: float) -> bool:
        """Whether ``Q(s, pi(s)) >= max_b Q(s, b) - tol`` in every state.

        Args:
            q_values: ``[S * A]`` this policy's action values.
        """
        best = np.maximum.reduce(q_values.reshape(self.n_states, self.n_actions), axis=1)
        return float(np.maximum.reduce(best - q_values[self.policy_index])) <= tol

    def q_values(self, theta: np.ndarray) -> np.ndarray:
        """``Q^pi`` of parameters ``theta [d]``, flattened ``[S * A]``."""
        raise NotImplementedError

    def q_direction(self, k: int) -> np.ndarray:
        """``dQ^pi / dtheta_k``, ``[S * A]``: a move of ``theta_k`` by ``step`` adds ``step`` times it."""
        raise NotImplementedError

    def switched(self, states: np.ndarray, actions: np.ndarray) -> PolicyTracker:
        """The tracker of ``pi`` with ``pi(states) = actions``; ``self`` unchanged.

        Args:
            states: ``[k]`` distinct states whose action changes.
            actions: ``[k]`` their new actions.
        """
        new = self._copy()
        policy = self.policy.copy()
        policy[states] = actions
        new._rebuild(policy)
        new.solves = self.solves + 1
        return new

    @property
    def nbytes(self) -> int:
        """Memory held by the policy-specific arrays."""
        raise NotImplementedError


class StateRewardTracker(PolicyTracker):
    """Tracker for one free reward per state (``theta = R``, ``d = S``).

    Keeps ``M_pi`` transposed (a column of ``M_pi`` is a contiguous row): the
    direction ``e_k + gamma P M_pi[:, k]`` of a move is formed on demand in
    ``O(S A)``, and a policy switch updates ``M_pi`` by Woodbury.
    """

    def __init__(self, model: TabularMDP, policy: np.ndarray, *, refresh_every: int = 128) -> None:
        """Build the tracker of ``policy`` with one full solve.

        Args:
            model: the tabular model.
            policy: ``[S]`` deterministic policy.
            refresh_every: low-rank updates after which ``M_pi`` is recomputed
                from scratch, so rounding cannot build up.
        """
        self._refresh_every = refresh_every
        super().__init__(model, policy)

    def _rebuild(self, policy: np.ndarray) -> None:
        self._set_policy(policy)
        self._inverse_t = torch.linalg.inv(self._system(policy)).T.contiguous().numpy()
        self._updates = 0

    def q_values(self, theta: np.ndarray) -> np.ndarray:
        values = theta @ self._inverse_t  # V^pi = M_pi R
        return np.repeat(theta, self.n_actions) + self._gamma * self._expected(values)

    def q_direction(self, k: int) -> np.ndarray:
        column = self._inverse_t[k][self._index_flat]  # M_pi[s', k] per successor
        if self._index.shape[2] == 1:
            direction = self._gamma * column
        else:
            direction = self._gamma * (self._prob_flat * column).reshape(-1, self._index.shape[2]).sum(1)
        direction[k * self.n_actions : (k + 1) * self.n_actions] += 1.0
        return direction

    def switched(self, states: np.ndarray, actions: np.ndarray) -> PolicyTracker:
        """As :meth:`PolicyTracker.switched`, by one Woodbury update, ``O(S^2 k)``.

        Changes in more than half the states, or ``refresh_every`` updates
        since the last full solve, make a fresh solve instead.
        """
        if 2 * len(states) > self.n_states or self._updates >= self._refresh_every:
            return super().switched(states, actions)
        new = self._copy()
        policy = self.policy.copy()
        policy[states] = actions
        new._set_policy(policy)
        g, Mt = self._gamma, self._inverse_t
        old = self.policy[states]
        idx_new, p_new = self._index[states, actions], self._prob[states, actions]  # [k, k_succ]
        idx_old, p_old = self._index[states, old], self._prob[states, old]
        # P_pi' = P_pi + E U^T, U's columns P[s, a_new] - P[s, a_old]; W = U^T M_pi
        W = np.einsum("kj,skj->ks", p_new, Mt[:, idx_new]) - np.einsum("kj,skj->ks", p_old, Mt[:, idx_old])
        capacitance = np.eye(len(states)) - g * W[:, states]
        CW = W / capacitance[0, 0] if len(states) == 1 else np.linalg.solve(capacitance, W)
        # M_pi' = M_pi + g (M_pi E) CW, transposed
        new._inverse_t = _add_product(Mt, CW.T, Mt[states], g)
        new._updates = self._updates + 1
        return new

    @property
    def nbytes(self) -> int:
        return self._inverse_t.nbytes


class FeatureRewardTracker(PolicyTracker):
    """Tracker for rewards linear in ``d`` features, ``R = F theta``.

    Keeps only ``(B_pi F)^T [d, S * A]``; a new policy is one solve of
    ``(I - gamma P_pi) X = F`` for ``X [S, d]``.
    """

    def __init__(self, model: TabularMDP, features: Tensor, policy: np.ndarray) -> None:
        """Build the tracker of ``policy`` with one solve.

        Args:
            model: the tabular model.
            features: ``[S, d]`` the reward features ``F``.
            policy: ``[S]`` deterministic policy.
        """
        self._F = features.to(torch.float64).contiguous()
        self._F_rows = np.repeat(self._F.numpy(), model.n_actions, axis=0)  # F[s] for each (s, a)
        super().__init__(model, policy)

    def _rebuild(self, policy: np.ndarray) -> None:
        self._set_policy(policy)
        X = torch.linalg.solve(self._system(policy), self._F).numpy()  # M_pi F
        # (B_pi F)[(s, a)] = F[s] + gamma E[(M_pi F)(s') | s, a]
        self._q_basis = np.ascontiguousarray((self._F_rows + self._gamma * self._expected(X)).T)

    def q_values(self, theta: np.ndarray) -> np.ndarray:
        return theta @ self._q_basis

    def q_direction(self, k: int) -> np.ndarray:
        return self._q_basis[k]

    @property
    def nbytes(self) -> int:
        return self._q_basis.nbytes


def make_tracker(model: TabularMDP, jacobian: Tensor | None, policy: np.ndarray) -> PolicyTracker:
    """The tracker for a family's reward Jacobian (``None``: one reward per state)."""
    if jacobian is None:
        return StateRewardTracker(model, policy)
    return FeatureRewardTracker(model, jacobian, policy)


class TrackerCache:
    """The most recently used trackers, by policy.

    A chain near a boundary between two optimal policies re-plans back and
    forth between the same few; a cached tracker skips the update.
    """

    def __init__(self, max_bytes: int = 2**26, max_entries: int = 4096) -> None:
        self.max_bytes, self.max_entries = max_bytes, max_entries
        self._entries: OrderedDict[bytes, PolicyTracker] = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, policy: np.ndarray) -> PolicyTracker | None:
        tracker = self._entries.get(policy.tobytes())
        if tracker is not None:
            self._entries.move_to_end(policy.tobytes())
        return tracker

    def put(self, tracker: PolicyTracker) -> None:
        self._entries[tracker.policy.tobytes()] = tracker
        self._entries.move_to_end(tracker.policy.tobytes())
        size = tracker.nbytes
        while len(self._entries) > max(1, min(self.max_entries, self.max_bytes // size)):
            self._entries.popitem(last=False)


def track_optimal_q(
    tracker: PolicyTracker,
    theta: np.ndarray,
    q_values: np.ndarray,
    *,
    tol: float = 1e-10,
    max_iter: int = 1000,
    cache: TrackerCache | None = None,
) -> tuple[PolicyTracker, np.ndarray, int, int]:
    """Policy iteration warm-started from ``tracker.policy`` for parameters ``theta``.

    Args:
        tracker: the current policy's tracker.
        theta: ``[d]`` the proposal's parameters.
        q_values: ``[S * A]`` ``Q^pi(theta)`` of the current policy.
        tol: a state is greedy if ``Q(s, pi(s)) >= max_b Q(s, b) - tol``.
        max_iter: cap on improvement rounds.
        cache: trackers of recent policies, looked up before updating and
            filled with the new ones.

    Returns:
        ``(tracker, q_values, switches, solves)``: the tracker of a policy
        greedy for its own values (``tracker`` itself when ``pi`` already
        was), its ``Q^pi(theta) = Q*(theta)`` up to ``tol / (1 - gamma)``, the
        number of state-action switches made and of fresh ``O(S^3)`` solves.

    Raises:
        PlanningError: still improving after ``max_iter`` rounds.
    """
    S, A = tracker.n_states, tracker.n_actions
    rows = np.arange(S)
    switches = solves = 0
    for _ in range(max_iter):
        q = q_values.reshape(S, A)
        behind = np.flatnonzero(q[rows, tracker.policy] < q.max(1) - tol)
        if behind.size == 0:
            return tracker, q_values, switches, solves
        actions = q[behind].argmax(1)
        known = None
        if cache is not None:
            policy = tracker.policy.copy()
            policy[behind] = actions
            known = cache.get(policy)
        if known is None:
            updated = tracker.switched(behind, actions)
            solves += updated.solves - tracker.solves
            tracker = updated
            if cache is not None:
                cache.put(tracker)
        else:
            tracker = known
        q_values = tracker.q_values(theta)
        switches += behind.size
    raise PlanningError(f"warm-started policy iteration did not stabilise in max_iter={max_iter} rounds")
