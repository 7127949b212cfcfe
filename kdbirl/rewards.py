"""Reward families: maps from parameters ``theta [B, d]`` to rewards ``[B, S]``.

- :class:`FeatureReward`: ``R(s) = w^T phi(s)`` for user features ``phi``.
- :class:`LinearReward`: the paper's ``R(s) = beta^T (x, y)``; prior box ``[-1, 1]^2``.
- :class:`NonparametricReward`: one value per state; prior box ``[0, 1]^S``.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from kdbirl.envs.mdp import TabularMDP
from kdbirl.validate import as_tensor


class RewardFamily:
    """A parametric family of state rewards with a uniform prior box.

    Attributes:
        name: short name used in configs (``linear``, ``nonparametric``, ``features``).
        n_states: ``S``.
        dim: parameter dimension ``d``.
        low, high: ``[d]`` float64 prior box bounds.
        reward_metric: the reward distance KD-BIRL uses by default for it.
    """

    name = "family"
    reward_metric = "euclidean"

    def __init__(self, n_states: int, dim: int, low: Any, high: Any) -> None:
        self.n_states = n_states
        self.dim = dim
        self.low = self._bound("low", low)
        self.high = self._bound("high", high)
        if not (self.low < self.high).all():
            raise ValueError(f"prior: got low {self.low.tolist()} and high {self.high.tolist()}, expected low < high")

    def _bound(self, name: str, value: Any) -> Tensor:
        t = as_tensor(f"prior.{name}", value, dtype=torch.float64)
        if t.ndim == 0:
            t = t.expand(self.dim).clone()
        if t.shape != (self.dim,):
            raise ValueError(f"prior.{name}: got shape {tuple(t.shape)}, expected a scalar or ({self.dim},)")
        return t

    def check_params(self, theta: Tensor) -> Tensor:
        """Validate a parameter batch ``[B, d]`` (or one ``[d]`` vector)."""
        theta = torch.as_tensor(theta)
        if theta.shape[-1:] != (self.dim,) or theta.ndim not in (1, 2):
            raise ValueError(f"theta: got shape {tuple(theta.shape)}, expected [B, {self.dim}] or [{self.dim}]")
        return theta

    def rewards(self, theta: Tensor) -> Tensor:
        """Rewards ``[B, S]`` (or ``[S]``) of parameters ``[B, d]`` (or ``[d]``)."""
        raise NotImplementedError

    def sample_prior(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` parameter vectors ``[n, d]`` uniform in the prior box."""
        u = torch.rand(n, self.dim, dtype=torch.float64, generator=generator)
        return self.low + (self.high - self.low) * u

    def in_support(self, theta: Tensor) -> Tensor:
        """``[B]`` bool: inside the prior box."""
        return ((theta >= self.low) & (theta <= self.high)).all(-1)


class FeatureReward(RewardFamily):
    """``R(s) = w^T phi(s)`` for features ``phi [S, d]``."""

    name = "features"
    reward_metric = "euclidean"

    def __init__(self, features: Tensor, low: Any = -1.0, high: Any = 1.0) -> None:
        features = as_tensor("features", features, dtype=torch.float64, ndim=2)
        self.features = features
        super().__init__(features.shape[0], features.shape[1], low, high)

    def rewards(self, theta: Tensor) -> Tensor:
        theta = self.check_params(theta)
        return theta.to(self.features.dtype) @ self.features.T


class LinearReward(FeatureReward):
    """The paper's linear reward ``R(s) = beta^T (x, y)`` on the model's features."""

    name = "linear"
    reward_metric = "cosine"

    def __init__(self, model: TabularMDP, low: Any = -1.0, high: Any = 1.0) -> None:
        super().__init__(model.features, low, high)


class NonparametricReward(RewardFamily):
    """One free reward per state: ``R(s) = theta_s``, prior box ``[0, 1]^S``."""

    name = "nonparametric"
    reward_metric = "euclidean"

    def __init__(self, n_states: int, low: Any = 0.0, high: Any = 1.0) -> None:
        super().__init__(n_states, n_states, low, high)

    def rewards(self, theta: Tensor) -> Tensor:
        return self.check_params(theta).to(torch.float64)


def check_reward(name: str, reward: Any, n_states: int) -> Tensor:
    """Validate a reward batch ``[K, S]`` or a single ``[S]`` vector (float64)."""
    r = as_tensor(name, reward, dtype=torch.float64)
    if r.ndim not in (1, 2) or r.shape[-1] != n_states:
        raise ValueError(f"{name}: got shape {tuple(r.shape)}, expected [{n_states}] or [K, {n_states}]")
    return r


def make_reward_family(name: str, model: TabularMDP, low: Any = None, high: Any = None) -> RewardFamily:
    """Build a family by its config name, with its default prior box unless given."""
    box = {k: v for k, v in (("low", low), ("high", high)) if v is not None}
    if name == "linear":
        return LinearReward(model, **box)
    if name == "nonparametric":
        return NonparametricReward(model.n_states, **box)
    if name == "features":
        return FeatureReward(model.features, **box)
    raise ValueError(f"reward.family: got {name!r}, expected one of 'linear', 'nonparametric', 'features'")
