"""The tabular MDP every planner, agent and metric works on."""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch
from torch import Tensor

from kdbirl.validate import check_float


@dataclass(frozen=True)
class TabularMDP:
    """A finite MDP in the ``(S, A, S)`` convention, with a state-only reward slot.

    Rewards are not part of the model: planners take them as ``[K, S]`` tensors,
    so one model serves every reward a method visits.
    """

    transitions: Tensor
    """``[S, A, S]`` float64, ``transitions[s, a, s'] = P(s' | s, a)``; rows sum to one."""
    gamma: float
    """Discount factor in (0, 1)."""
    start_distribution: Tensor
    """``[S]`` float64, distribution of the first state; sums to one."""
    state_coords: Tensor
    """``[S, p]`` float64, a coordinate vector per state (``(x, y)`` on Gridworld)."""
    features: Tensor
    """``[S, d_phi]`` float64, default reward features (``(x, y)`` on Gridworld)."""
    action_moves: Tensor | None = None
    """``[A, p]`` float64, displacement of each action, where it has one (Gridworld)."""
    action_mask: Tensor | None = None
    """``[S, A]`` bool, the actions planning and agents may choose in each state
    (``None``: all). Planners give the others ``Q = -inf``, so greedy and
    Boltzmann agents never take them; their transitions stay defined."""
    terminal_mask: Tensor | None = None
    """``[S]`` bool, states where an episode has ended (absorbing, e.g. a control
    task's goal; ``None``: none). Every feature set is zero there
    (:func:`kdbirl.rewards.feature_matrix`), so a feature reward earns nothing after the end."""
    _successors: tuple[Tensor, Tensor] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        P = self.transitions
        if P.ndim != 3 or P.shape[0] != P.shape[2]:
            raise ValueError(f"transitions: got shape {tuple(P.shape)}, expected (S, A, S)")
        S = P.shape[0]
        check_float("gamma", self.gamma, low=0.0, high=1.0, low_open=True, high_open=True)
        if not torch.allclose(P.sum(-1), torch.ones((), dtype=P.dtype), atol=1e-8) or (P < 0).any():
            raise ValueError("transitions: rows must be probability distributions (non-negative, sum to one)")
        for name, t, shape0 in (
            ("start_distribution", self.start_distribution, S),
            ("state_coords", self.state_coords, S),
            ("features", self.features, S),
        ):
            if t.shape[0] != shape0:
                raise ValueError(f"{name}: got leading size {t.shape[0]}, expected S = {S}")
        if abs(float(self.start_distribution.sum()) - 1.0) > 1e-8:
            raise ValueError("start_distribution: must sum to one")
        if self.action_mask is not None:
            m = self.action_mask
            if m.shape != P.shape[:2] or m.dtype != torch.bool:
                raise ValueError(f"action_mask: got shape {tuple(m.shape)} dtype {m.dtype}, expected bool {tuple(P.shape[:2])}")
            if not m.any(-1).all():
                row = int((~m.any(-1)).nonzero()[0, 0])
                raise ValueError(f"action_mask: got no allowed action in state {row}, expected at least one per state")
        if self.terminal_mask is not None:
            t = self.terminal_mask
            if t.shape != (S,) or t.dtype != torch.bool:
                raise ValueError(f"terminal_mask: got shape {tuple(t.shape)} dtype {t.dtype}, expected bool ({S},)")

    def action_bias(self, dtype: torch.dtype = torch.float64) -> Tensor | None:
        """``[S, A]`` 0 where an action is allowed and ``-inf`` where masked (``None`` without a mask)."""
        if self.action_mask is None:
            return None
        return torch.zeros(self.action_mask.shape, dtype=dtype).masked_fill_(~self.action_mask, float("-inf"))

    def __getstate__(self) -> dict:
        """Pickle the fields only: planners cache closures on the model (not picklable),
        and a model sent to a worker (``kdbirl/executors``) rebuilds them there."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def n_states(self) -> int:
        return self.transitions.shape[0]

    @property
    def n_actions(self) -> int:
        return self.transitions.shape[1]

    def successors(self) -> tuple[Tensor, Tensor]:
        """Padded sparse form of the transitions, cached.

        Returns:
            ``(index, prob)``, both ``[S, A, k]``: the ``k`` possible next states
            of each ``(s, a)`` and their probabilities (zero-padded), with ``k``
            the largest number of successors of any pair.
        """
        if self._successors is None:
            P = self.transitions
            nnz = (P > 0).sum(-1)
            k = int(nnz.max())
            prob, index = torch.topk(P, k, dim=-1)
            object.__setattr__(self, "_successors", (index, prob))
        return self._successors  # type: ignore[return-value]
