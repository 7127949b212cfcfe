"""AVRIL's training data: quadruples ``(s, a, s', a')`` of consecutive steps of
one trajectory, with states as observation vectors.

The last step of a trajectory has no next action, so it gives no quadruple;
a data set made only of single-step trajectories gives none at all and is
rejected.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from kdbirl.demos import Demonstrations
from kdbirl.validate import as_tensor

_NO_QUADRUPLES = (
    "every trajectory has a single step, so there is no (s, a, s', a') quadruple; "
    "AVRIL needs trajectories of at least two steps"
)


def _observations(name: str, value: Tensor, n: int | None = None) -> Tensor:
    t = as_tensor(name, value, ndim=2)
    if not (t.is_floating_point() or t.dtype in (torch.int64, torch.int32, torch.bool, torch.uint8)):
        raise ValueError(f"{name}: got dtype {t.dtype}, expected real-valued observations")
    if n is not None and t.shape[0] != n:
        raise ValueError(f"{name}: got {t.shape[0]} rows, expected {n} (one per quadruple)")
    return t.to(torch.float32)


def _actions(name: str, value: Tensor, n: int) -> Tensor:
    t = as_tensor(name, value, ndim=1)
    if t.is_floating_point() or t.dtype == torch.bool:
        raise ValueError(f"{name}: got dtype {t.dtype}, expected integer action indices")
    if t.shape[0] != n:
        raise ValueError(f"{name}: got {t.shape[0]} entries, expected {n} (one per quadruple)")
    return t.long()


@dataclass(frozen=True)
class Quadruples:
    """``n`` quadruples ``(s, a, s', a')`` with vector observations."""

    observations: Tensor
    """``[n, d]`` float32 observation of ``s``."""
    actions: Tensor
    """``[n]`` long action ``a`` taken in ``s``."""
    next_observations: Tensor
    """``[n, d]`` float32 observation of the next state ``s'``."""
    next_actions: Tensor
    """``[n]`` long action ``a'`` the expert took in ``s'``."""

    def __post_init__(self) -> None:
        obs = _observations("observations", self.observations)
        n = obs.shape[0]
        if n == 0:
            raise ValueError(f"quadruples: got none, expected at least one ({_NO_QUADRUPLES})")
        nxt = _observations("next_observations", self.next_observations, n)
        if nxt.shape[1] != obs.shape[1]:
            raise ValueError(
                f"next_observations: got width {nxt.shape[1]}, expected {obs.shape[1]} (the width of observations)"
            )
        object.__setattr__(self, "observations", obs)
        object.__setattr__(self, "next_observations", nxt)
        object.__setattr__(self, "actions", _actions("actions", self.actions, n))
        object.__setattr__(self, "next_actions", _actions("next_actions", self.next_actions, n))

    def __len__(self) -> int:
        return self.observations.shape[0]

    @property
    def obs_dim(self) -> int:
        """Observation width ``d``."""
        return self.observations.shape[1]

    def validate_for(self, obs_dim: int, n_actions: int) -> None:
        """Raise ``ValueError`` unless observations are ``obs_dim`` wide and actions lie in ``[0, n_actions)``."""
        if self.obs_dim != obs_dim:
            raise ValueError(f"observations: got width {self.obs_dim}, expected obs_dim = {obs_dim}")
        for name, t in (("actions", self.actions), ("next_actions", self.next_actions)):
            bad = (t < 0) | (t >= n_actions)
            if bad.any():
                hint = " (a trajectory's last step has no next action: drop it)" if int(t[bad][0]) == -1 else ""
                raise ValueError(f"{name}: value {int(t[bad][0])} out of range, expected [0, {n_actions}){hint}")

    def astuple(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(observations, actions, next_observations, next_actions)``, the order :meth:`AVRIL.fit` takes."""
        return self.observations, self.actions, self.next_observations, self.next_actions


def quadruples_from_demonstrations(demos: Demonstrations, state_observations: Tensor) -> Quadruples:
    """Quadruples of tabular demonstrations, each state replaced by its observation.

    Args:
        demos: pairs with successors; those whose ``next_actions`` is ``-1``
            (a trajectory's last step) are dropped.
        state_observations: ``[S, d]`` observation vector of every state
            (e.g. one-hot rows or coordinates).

    Raises:
        ValueError: no pair has a next action, or a state is out of range.
    """
    table = _observations("state_observations", state_observations)
    quads = demos.quadruples()
    if len(quads) == 0:
        raise ValueError(f"demonstrations: {_NO_QUADRUPLES}")
    S = table.shape[0]
    for name, t in (("states", quads.states), ("next_states", quads.next_states)):
        bad = (t < 0) | (t >= S)
        if bad.any():
            raise ValueError(f"demonstrations.{name}: value {int(t[bad][0])} out of range, expected [0, {S})")
    return Quadruples(table[quads.states], quads.actions, table[quads.next_states], quads.next_actions)


def quadruples_from_trajectories(observations: Sequence[Tensor], actions: Sequence[Tensor]) -> Quadruples:
    """Quadruples of whole trajectories from any environment with vector observations.

    Args:
        observations: per trajectory ``[T_i, d]`` (or ``[T_i + 1, d]`` with the
            final observation after the last action, which is not needed).
        actions: per trajectory ``[T_i]`` long.

    Returns:
        ``sum_i (T_i - 1)`` quadruples ``(o_t, a_t, o_{t+1}, a_{t+1})``.

    Raises:
        ValueError: the lists differ in length, a trajectory's observations and
            actions do not line up, or no trajectory has two steps.
    """
    if len(observations) != len(actions):
        raise ValueError(
            f"observations: got {len(observations)} trajectories, expected {len(actions)} (as many as actions)"
        )
    parts: list[tuple[Tensor, Tensor]] = []
    for i, (obs, act) in enumerate(zip(observations, actions)):
        act = torch.as_tensor(act)
        obs = _observations(f"observations[{i}]", obs)
        T = act.shape[0] if act.ndim == 1 else -1
        if T < 0 or obs.shape[0] not in (T, T + 1):
            raise ValueError(
                f"observations[{i}]: got shape {tuple(obs.shape)} with actions {tuple(act.shape)}, "
                "expected [T, d] or [T + 1, d] with [T] actions"
            )
        parts.append((obs[:T], _actions(f"actions[{i}]", act, T)))
    usable = [(o, a) for o, a in parts if a.shape[0] >= 2]
    if not usable:
        raise ValueError(f"trajectories: {_NO_QUADRUPLES}")
    widths = {o.shape[1] for o, _ in usable}
    if len(widths) > 1:
        raise ValueError(f"observations: trajectories have widths {sorted(widths)}, expected one width")
    return Quadruples(
        torch.cat([o[:-1] for o, _ in usable]),
        torch.cat([a[:-1] for _, a in usable]),
        torch.cat([o[1:] for o, _ in usable]),
        torch.cat([a[1:] for _, a in usable]),
    )
