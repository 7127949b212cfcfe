"""Training pairs merged by input and by reward, with counts (METHODS.md section 4).

The CKDE sums over ``m`` training pairs, but most of them repeat: a Gridworld has
few distinct (state, action) encodings and every reward contributes many pairs.
:func:`merge_training_pairs` reduces them to ``U`` distinct inputs, ``K`` distinct
rewards and ``P`` distinct (input, reward) combinations with counts, which the
likelihood's cached state kernel is built from.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from kdbirl.validate import as_tensor

@dataclass(frozen=True)
class MergedPairs:
    """Training pairs merged by input and by reward, with counts.

    Built by :func:`merge_training_pairs` (on the CPU); every reward and every
    input occurs in at least one combination.
    """

    unique_inputs: Tensor
    """``[U, d_x]`` the distinct training inputs."""
    rewards: Tensor
    """``[K, d_r]`` the distinct training rewards."""
    pair_input_index: Tensor
    """``[P]`` long, input of each distinct (input, reward) combination."""
    pair_reward_index: Tensor
    """``[P]`` long, reward of each combination."""
    pair_counts: Tensor
    """``[P]`` long, number of training pairs in each combination (>= 1)."""

    @property
    def n_pairs(self) -> int:
        """``m``, the number of training pairs."""
        return int(self.pair_counts.sum())

    def input_counts(self) -> Tensor:
        """``[U]`` long, number of training pairs with each input."""
        return torch.zeros(self.unique_inputs.shape[0], dtype=torch.long).index_add_(
            0, self.pair_input_index, self.pair_counts)

    def reward_counts(self) -> Tensor:
        """``[K]`` long, ``n_k``: number of training pairs of each reward."""
        return torch.zeros(self.rewards.shape[0], dtype=torch.long).index_add_(
            0, self.pair_reward_index, self.pair_counts)

    def subset(self, keep: Tensor) -> MergedPairs:
        """The combinations where ``keep [P]`` is true, with unused inputs and rewards dropped."""
        pin, pk = self.pair_input_index[keep], self.pair_reward_index[keep]
        used_in, new_in = torch.unique(pin, return_inverse=True)
        used_k, new_k = torch.unique(pk, return_inverse=True)
        return MergedPairs(self.unique_inputs[used_in], self.rewards[used_k], new_in, new_k, self.pair_counts[keep])


def unique_rows(x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``torch.unique(x, dim=0, return_inverse=True, return_counts=True)`` for a ``[m, d]`` matrix.

    The same rows in the same (lexicographic) order, by ``d`` stable one-column sorts and a
    comparison of neighbours. Why not ``torch.unique(dim=0)`` itself: on the CPU it sorts rows
    with a generic comparator, 20x slower at the l = 64 training set's ``m = 128826`` rows of 4
    columns (about a third of building that training set's likelihood; ``docs/calibration.md``).
    """
    m = x.shape[0]
    order = torch.arange(m, device=x.device)
    for j in reversed(range(x.shape[1])):  # least significant column first: a lexicographic order
        order = order[torch.argsort(x[order, j], stable=True)]
    rows = x[order]
    new = torch.ones(m, dtype=torch.bool, device=x.device)
    if m > 1:
        new[1:] = (rows[1:] != rows[:-1]).any(1)
    group = torch.cumsum(new, 0) - 1
    inverse = torch.empty(m, dtype=torch.long, device=x.device)
    inverse[order] = group
    return rows[new], inverse, torch.bincount(group, minlength=int(new.sum()))


def _check_matrix(name: str, value: Any, *, width: int | None = None, width_of: str = "") -> Tensor:
    t = as_tensor(name, value, ndim=2)
    if not t.is_floating_point():
        t = t.to(torch.float64)
    if t.shape[0] == 0:
        raise ValueError(f"{name}: got an empty set (shape {tuple(t.shape)}), expected at least one row")
    if width is not None and t.shape[1] != width:
        raise ValueError(f"{name}: got width {t.shape[1]} (shape {tuple(t.shape)}), expected {width}{width_of}")
    return t


def merge_training_pairs(train_inputs: Any, reward_params: Any, reward_index: Any) -> MergedPairs:
    """Merge training pairs by input and by reward.

    Args:
        train_inputs: ``[m, d_x]`` encoded training pairs.
        reward_params: ``[K0, d_r]`` reward parameters (duplicate rows and
            rewards without pairs are allowed; they are merged or dropped).
        reward_index: ``[m]`` integer, the reward of each pair.

    Returns:
        The :class:`MergedPairs` (float64 inputs and rewards).
    """
    inputs = _check_matrix("train_inputs", train_inputs).detach().cpu().to(torch.float64)
    params = _check_matrix("reward_params", reward_params).detach().cpu().to(torch.float64)
    index = torch.as_tensor(reward_index).cpu()
    m = inputs.shape[0]
    if index.ndim != 1 or index.shape[0] != m or index.is_floating_point() or index.dtype == torch.bool:
        raise ValueError(
            f"reward_index: got shape {tuple(index.shape)} and dtype {index.dtype}, expected [{m}] integers "
            "(one per row of train_inputs)"
        )
    index = index.long()
    if index.min() < 0 or index.max() >= params.shape[0]:
        raise ValueError(
            f"reward_index: got values in [{int(index.min())}, {int(index.max())}], expected [0, {params.shape[0]})"
        )
    unique_inputs, input_of_pair, _ = unique_rows(inputs)
    unique_params, param_to_unique, _ = unique_rows(params)
    used, reward_of_pair = torch.unique(param_to_unique[index], return_inverse=True)
    rewards = unique_params[used]
    # (input, reward) combinations as one key, input-major: the order of a row-unique of the pairs
    K = used.shape[0]
    keys, counts = torch.unique(input_of_pair * K + reward_of_pair, return_counts=True)
    return MergedPairs(unique_inputs, rewards, (keys // K).contiguous(), (keys % K).contiguous(), counts)


def _merge_pair_rewards(train_inputs: Any, train_rewards: Any) -> MergedPairs:
    """:func:`merge_training_pairs` for one reward row per pair (``[m, d_x]``, ``[m, d_r]``)."""
    inputs = _check_matrix("train_inputs", train_inputs)
    rewards = _check_matrix("train_rewards", train_rewards)
    if rewards.shape[0] != inputs.shape[0]:
        raise ValueError(
            f"train_rewards: got {rewards.shape[0]} rows, expected {inputs.shape[0]} (one per row of train_inputs)"
        )
    return merge_training_pairs(inputs, rewards, torch.arange(rewards.shape[0]))

