"""BIRL's Boltzmann likelihood of the expert's pairs (METHODS.md section 7).

    log L(R) = sum_i [alpha Q*(s_i, a_i; R) - logsumexp_b alpha Q*(s_i, b; R)]

The sum runs over pairs with the per-state normaliser kept and no
per-trajectory averaging. It only reads ``Q*`` at the states the expert
visited, so the pairs are merged once into counts per visited state and
action; the value is unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from kdbirl.demos import Demonstrations


@dataclass(frozen=True)
class ExpertCounts:
    """The expert's pairs merged into counts over the ``U`` states they visit.

    Held as NumPy arrays: the sampler evaluates the likelihood once per step
    on small arrays, where NumPy's per-call cost is a fraction of torch's.
    """

    n_states: int
    """``S``."""
    n_actions: int
    """``A``."""
    states: np.ndarray
    """``[U]`` int64, the distinct visited states, sorted."""
    action_counts: np.ndarray
    """``[U, A]`` float64, how often the expert took each action in each visited state."""
    state_counts: np.ndarray
    """``[U]`` float64, visits per state (row sums of ``action_counts``)."""
    flat_index: np.ndarray
    """``[U, A]`` int64, positions of ``(s, a)`` in a flattened ``[S * A]`` Q vector."""
    taken_index: np.ndarray
    """``[T]`` int64, positions in ``[U * A]`` of the pairs the expert took at least once."""
    taken_counts: np.ndarray
    """``[T]`` float64, how often each of those pairs was taken."""

    @classmethod
    def from_demonstrations(cls, expert: Demonstrations, n_states: int, n_actions: int) -> ExpertCounts:
        """Count the pairs of ``expert`` (validated against ``S`` and ``A``).

        Raises:
            ValueError: the set is empty or a state or action is out of range.
        """
        expert.validate_for(n_states, n_actions)
        pair_index = expert.states * n_actions + expert.actions
        counts = torch.bincount(pair_index, minlength=n_states * n_actions).reshape(n_states, n_actions)
        visited = torch.nonzero(counts.sum(-1)).reshape(-1)
        action_counts = counts[visited].to(torch.float64).numpy()
        states = visited.numpy().astype(np.int64)
        flat = states[:, None] * n_actions + np.arange(n_actions, dtype=np.int64)[None, :]
        taken = np.flatnonzero(action_counts.reshape(-1))
        return cls(n_states, n_actions, states, action_counts, action_counts.sum(1), flat, taken,
                   action_counts.reshape(-1)[taken])

    def log_likelihood(self, q_values: np.ndarray, alpha: float) -> float:
        """``log L`` of one reward from its optimal action values.

        Actions a model masks (``Q = -inf``, :attr:`TabularMDP.action_mask`)
        drop out of the normaliser; a pair taking one has likelihood 0.

        Args:
            q_values: ``[S * A]`` (or ``[S, A]``) float64 ``Q*`` of the reward.
            alpha: Boltzmann confidence, > 0.

        Returns:
            The log-likelihood of all the expert's pairs.
        """
        x = alpha * q_values.reshape(-1)[self.flat_index]  # [U, A]
        top = np.maximum.reduce(x, axis=1)
        log_norm = top + np.log(np.add.reduce(np.exp(x - top[:, None]), axis=1))
        # only the taken pairs' terms: a never-taken masked action (0 * -inf) must not give NaN
        return float(np.dot(self.taken_counts, x.reshape(-1)[self.taken_index]) - np.dot(self.state_counts, log_norm))


def boltzmann_log_likelihood(q_values: Tensor, expert: Demonstrations, alpha: float) -> Tensor:
    """Batched ``log L`` straight from the pairs (the reference the counts reproduce).

    Args:
        q_values: ``[K, S, A]`` optimal action values of ``K`` rewards.
        expert: the ``n`` expert pairs.
        alpha: Boltzmann confidence.

    Returns:
        ``[K]`` log-likelihoods.
    """
    log_policy = torch.log_softmax(alpha * q_values, dim=-1)
    return log_policy[:, expert.states, expert.actions].sum(-1)
