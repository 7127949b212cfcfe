"""MountainCar-v0 (gymnasium) as a continuous-state control task of the harness (``env: {name: mountaincar}``).

Dynamics: gymnasium's ``MountainCarEnv.step``, vectorised in float64 torch with the
constants read from gymnasium's own class (force, gravity, speed and position
bounds, goal position and velocity): ``v += (a - 1) force - cos(3 x) gravity``,
clipped to ``[-max_speed, max_speed]``; ``x += v``, clipped to the position bounds;
``v = 0`` at the left wall when moving left; the episode ends once
``x >= goal_position`` and ``v >= goal_velocity``. Starts: ``x ~ U(-0.6, -0.4)``,
``v = 0`` (the evaluation uses ``quadrature`` evenly spaced starts there). Actions:
0 push left, 1 no push, 2 push right (``action_moves`` -1, 0, 1). Observations are
``(position, velocity)``; the recorded states are gymnasium's float64 ``env.state``
(its returned observation is that state rounded to float32).

Discretisation: the interpolation MDP of :mod:`kdbirl.envs.control` on ``bins``
nodes per dimension over the observation box; the goal region's nodes and every
step into it go to one absorbing goal state.

Reward features (the environment's default ``reward: {family: features}``):
``rbf_count`` Gaussian bumps of width ``rbf_width`` on a lattice over the
(position, velocity) box mapped to the unit square (:func:`kdbirl.rewards.rbf_features`),
plus, with ``bias: true``, a constant feature 1 (weight -1 on it alone is
gymnasium's own reward, -1 per step until the goal); zero at the goal. The
prior box is the features family's ``[-1, 1]^D``.
"""
from __future__ import annotations

from functools import cached_property

import torch
from pydantic import Field, field_validator
from torch import Tensor

from kdbirl.envs.control import ControlTask
from kdbirl.envs.registry import Environment, EnvSettings
from kdbirl.rewards import rbf_features

MAX_EPISODE_STEPS = 200
"""gymnasium's ``TimeLimit`` for MountainCar-v0: the default horizon."""
START_LOW, START_HIGH = -0.6, -0.4
"""gymnasium's reset range of the position (velocity 0)."""


class MountainCarDynamics:
    """gymnasium's MountainCar physics on batches of states (constants from ``MountainCarEnv``)."""

    n_actions = 3

    def __init__(self) -> None:
        from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

        env = MountainCarEnv()
        self.min_position, self.max_position = float(env.min_position), float(env.max_position)
        self.max_speed, self.force, self.gravity = float(env.max_speed), float(env.force), float(env.gravity)
        self.goal_position, self.goal_velocity = float(env.goal_position), float(env.goal_velocity)
        self.low = torch.tensor([self.min_position, -self.max_speed], dtype=torch.float64)
        self.high = torch.tensor([self.max_position, self.max_speed], dtype=torch.float64)
        self.action_moves = torch.tensor([[-1.0], [0.0], [1.0]], dtype=torch.float64)

    def step(self, x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """``(x' [n, 2], terminated [n])``, in gymnasium's order of operations."""
        position, velocity = x[:, 0], x[:, 1]
        velocity = velocity + ((a - 1).to(torch.float64) * self.force + torch.cos(3 * position) * (-self.gravity))
        velocity = velocity.clamp(-self.max_speed, self.max_speed)
        position = (position + velocity).clamp(self.min_position, self.max_position)
        velocity = torch.where((position == self.min_position) & (velocity < 0), torch.zeros_like(velocity), velocity)
        nxt = torch.stack([position, velocity], 1)
        return nxt, self.terminal(nxt)

    def terminal(self, x: Tensor) -> Tensor:
        return (x[:, 0] >= self.goal_position) & (x[:, 1] >= self.goal_velocity)

    def reset(self, n: int, generator: torch.Generator) -> Tensor:
        u = torch.rand(n, dtype=torch.float64, generator=generator)
        return torch.stack([START_LOW + (START_HIGH - START_LOW) * u, torch.zeros(n, dtype=torch.float64)], 1)

    def start_states(self, n: int) -> Tensor:
        pos = torch.linspace(START_LOW, START_HIGH, n, dtype=torch.float64) if n > 1 else \
            torch.tensor([(START_LOW + START_HIGH) / 2], dtype=torch.float64)
        return torch.stack([pos, torch.zeros(n, dtype=torch.float64)], 1)


class MountainCarSettings(EnvSettings):
    gamma: float = Field(0.99, gt=0.0, lt=1.0)
    """Discount in (0, 1); MountainCar needs a long horizon (about 100 steps to the goal)."""
    bins: list[int] = Field(default_factory=lambda: [31, 31])
    """Grid nodes along position and velocity (two values, each >= 3)."""
    rbf_count: int = Field(4, ge=1)
    """Gaussian bumps of the default features (a lattice, :func:`kdbirl.rewards.lattice_shape`)."""
    rbf_width: float = Field(0.3, gt=0.0)
    """Their standard deviation in units of the unit square."""
    bias: bool = False
    """Add a constant feature (gymnasium's -1 per step is weight -1 on it)."""
    quadrature: int = Field(51, ge=1, le=10_000)
    """Evenly spaced start positions for the start distribution and every evaluation."""

    @field_validator("bins")
    @classmethod
    def _bins(cls, v: list[int]) -> list[int]:
        if len(v) != 2 or any(b < 3 for b in v):
            raise ValueError(f"bins: got {list(v)}, expected two values >= 3 (position, velocity)")
        if v[0] * v[1] > 6000:
            raise ValueError(f"bins: got {list(v)}, expected at most 6000 nodes (the model is dense, "
                             "A S^2 float64)")
        return v


class MountainCar(Environment):
    """MountainCar-v0 on its interpolation MDP (module docstring); horizon 200 by default."""

    name = "mountaincar"
    Settings = MountainCarSettings

    @property
    def default_horizon(self) -> int:
        return MAX_EPISODE_STEPS

    @cached_property
    def task(self) -> ControlTask:
        s = self.settings
        return ControlTask(MountainCarDynamics(), tuple(s.bins), s.gamma, features=self._features,
                           quadrature=s.quadrature)

    def _features(self, coords: Tensor) -> Tensor:
        s = self.settings
        phi = rbf_features(coords, s.rbf_count, s.rbf_width)
        return torch.cat([phi, torch.ones(phi.shape[0], 1, dtype=torch.float64)], 1) if s.bias else phi

    def build_model(self):
        return self.task.model

    def control_task(self) -> ControlTask:
        return self.task

    def feature_names(self) -> list[str]:
        names = [f"rbf{k}" for k in range(self.settings.rbf_count)]
        return names + ["bias"] if self.settings.bias else names

    def keep_pair(self, states: Tensor) -> Tensor:
        return states != self.task.goal
