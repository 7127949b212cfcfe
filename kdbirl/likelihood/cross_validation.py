"""Choosing the CKDE bandwidths ``(h, h')`` by likelihood cross-validation over reward groups.

The rules of thumb (:mod:`kdbirl.likelihood.bandwidth`) look at one kernel at a time;
cross-validation scores the pair together by how well a CKDE fitted on some training
rewards predicts the pairs of held-out ones.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from kdbirl.likelihood.ckde import DEFAULT_MEMORY_BUDGET_BYTES, CKDELikelihood
from kdbirl.likelihood.distances import MetricLike
from kdbirl.likelihood.pairs import MergedPairs, _merge_pair_rewards
from kdbirl.validate import check_float, check_int, check_seed

DEFAULT_CV_GRID = (0.01, 0.03, 0.1, 0.3, 1.0)
"""Candidate bandwidths of :func:`select_bandwidths_cv` when none are given."""


@dataclass(frozen=True)
class BandwidthSelection:
    """Result of :func:`select_bandwidths_cv`."""

    state_bandwidth: float
    """The chosen ``h``."""
    reward_bandwidth: float
    """The chosen ``h'``."""
    scores: Tensor
    """``[len(state_bandwidths), len(reward_bandwidths)]`` float64 mean held-out
    ``log p_hat(x_j | R_j)`` per training pair."""
    state_bandwidths: tuple[float, ...]
    """The candidate ``h`` values (rows of ``scores``)."""
    reward_bandwidths: tuple[float, ...]
    """The candidate ``h'`` values (columns of ``scores``)."""


def _check_grid(name: str, values: Sequence[float]) -> tuple[float, ...]:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__len__") or len(values) == 0:
        raise ValueError(f"{name}: got {values!r}, expected a non-empty sequence of positive numbers")
    return tuple(check_float(f"{name}[{i}]", v, low=0.0, low_open=True) for i, v in enumerate(values))


def select_bandwidths_cv(
    train_inputs: Tensor,
    train_rewards: Tensor,
    *,
    state_bandwidths: Sequence[float] = DEFAULT_CV_GRID,
    reward_bandwidths: Sequence[float] = DEFAULT_CV_GRID,
    n_folds: int = 5,
    state_metric: MetricLike = "euclidean",
    reward_metric: MetricLike = "cosine",
    memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES,
    seed: int = 0,
) -> BandwidthSelection:
    """Choose ``(h, h')`` on a grid by likelihood cross-validation over reward groups.

    The ``K`` distinct training rewards are split at random (seeded) into
    ``n_folds`` groups. For each group, the CKDE is fitted on the pairs of the
    other rewards and scores each held-out pair by ``log p_hat(x_j | R_j)``
    under its own reward. The pair with the highest mean score over all
    ``m`` pairs wins (ties: the first in grid order).

    Args:
        train_inputs: ``[m, d_x]`` encoded training pairs.
        train_rewards: ``[m, d_r]`` the reward parameters of each pair.
        state_bandwidths: candidate ``h`` values.
        reward_bandwidths: candidate ``h'`` values.
        n_folds: number of reward groups, in ``[2, K]``.
        state_metric, reward_metric, memory_budget_bytes: as :class:`CKDELikelihood`.
        seed: seed of the split.

    Returns:
        The :class:`BandwidthSelection`.
    """
    merged = _merge_pair_rewards(train_inputs, train_rewards)
    hs, hrs = _check_grid("state_bandwidths", state_bandwidths), _check_grid("reward_bandwidths", reward_bandwidths)
    K = merged.rewards.shape[0]
    n_folds = check_int("n_folds", n_folds, minimum=2)
    if n_folds > K:
        raise ValueError(f"n_folds: got {n_folds}, expected at most the number of distinct training rewards ({K})")
    gen = torch.Generator().manual_seed(check_seed("seed", seed))
    fold_of_reward = torch.empty(K, dtype=torch.long)
    fold_of_reward[torch.randperm(K, generator=gen)] = torch.arange(K) % n_folds
    fold_of_pair = fold_of_reward[merged.pair_reward_index]
    scores = torch.zeros(len(hs), len(hrs), dtype=torch.float64)
    for fold in range(n_folds):
        held = fold_of_pair == fold
        lik = CKDELikelihood.from_merged(
            merged.subset(~held), state_bandwidth=hs[0], reward_bandwidth=hrs[0], state_metric=state_metric,
            reward_metric=reward_metric, memory_budget_bytes=memory_budget_bytes)
        test = merged.subset(held)
        lik.set_expert(test.unique_inputs)
        for a, h in enumerate(hs):
            lik.state_bandwidth = h
            for b, h_r in enumerate(hrs):
                lik.reward_bandwidth = h_r
                scores[a, b] += _held_out_score(lik, test)
    scores /= merged.n_pairs
    best = int(torch.argmax(scores))  # first maximum in row-major (grid) order
    return BandwidthSelection(hs[best // len(hrs)], hrs[best % len(hrs)], scores, hs, hrs)


def _held_out_score(lik: CKDELikelihood, test: MergedPairs) -> float:
    """``sum_j log p_hat(x_j | R_j)`` over held-out pairs; ``lik``'s expert set is ``test.unique_inputs``."""
    n_u = test.unique_inputs.shape[0]
    step = max(1, lik.memory_budget_bytes // (8 * n_u))
    total = 0.0
    for k0 in range(0, test.rewards.shape[0], step):
        in_chunk = (test.pair_reward_index >= k0) & (test.pair_reward_index < k0 + step)
        with torch.no_grad():
            logp = lik.per_pair(None, test.rewards[k0:k0 + step]).double()  # [K_c, n_u]
        rows = test.pair_reward_index[in_chunk] - k0
        total += float((logp[rows, test.pair_input_index[in_chunk]] * test.pair_counts[in_chunk]).sum())
    return total
