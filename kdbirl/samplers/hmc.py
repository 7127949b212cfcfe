"""One HMC transition for a population of chains held as one ``[C, d]`` tensor.

Every leapfrog step makes one batched log-density-and-gradient call for all
chains, which is what the batched CKDE likelihood was built for. ChEES-HMC
(:mod:`kdbirl.samplers.chees`) and the HMC moves of tempered SMC
(:mod:`kdbirl.samplers.smc`) both call :func:`hmc_step`.

Written by hand rather than taken from Pyro because Pyro's HMC moves one chain
at a time (its ``num_chains > 1`` runs one process per chain).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

GradLogDensity = Callable[[Tensor], tuple[Tensor, Tensor]]
"""``u [C, d] -> (log p [C], grad log p [C, d])``, ``-inf`` with zero gradient where undefined."""

MAX_ENERGY_ERROR = 1000.0
"""An energy error above this (or a non-finite one) marks a transition divergent (Stan's threshold)."""


@dataclass(frozen=True)
class Metric:
    """The kinetic energy's metric: ``M^{-1}`` diagonal ``[d]`` or dense ``[d, d]``.

    Momenta are ``p ~ N(0, M)``, velocities ``M^{-1} p``, kinetic energy
    ``p^T M^{-1} p / 2``. :meth:`whiten` maps positions to the space where
    the metric is the identity (``L^{-1} x`` with ``M^{-1} = L L^T``).
    """

    inverse_mass: Tensor
    """``[d]`` (diagonal) or ``[d, d]`` (dense, symmetric positive definite)."""

    def __post_init__(self) -> None:
        if self.inverse_mass.ndim == 2:
            chol = torch.linalg.cholesky(self.inverse_mass)
            object.__setattr__(self, "_chol_inv", torch.linalg.solve_triangular(
                chol, torch.eye(chol.shape[0], dtype=chol.dtype), upper=False))

    @classmethod
    def identity(cls, dim: int, dtype: torch.dtype) -> Metric:
        return cls(torch.ones(dim, dtype=dtype))

    @property
    def dense(self) -> bool:
        return self.inverse_mass.ndim == 2

    def momentum(self, shape: torch.Size, generator: torch.Generator) -> Tensor:
        """``[C, d]`` draws from ``N(0, M)``."""
        z = torch.randn(shape, dtype=self.inverse_mass.dtype, generator=generator)
        return z @ self._chol_inv if self.dense else z / self.inverse_mass.sqrt()

    def velocity(self, p: Tensor) -> Tensor:
        """``M^{-1} p`` for ``p [C, d]``."""
        return p @ self.inverse_mass if self.dense else p * self.inverse_mass

    def kinetic(self, p: Tensor) -> Tensor:
        """``[C]`` kinetic energies."""
        return 0.5 * (self.velocity(p) * p).sum(-1)

    def whiten(self, x: Tensor) -> Tensor:
        """``L^{-1} x`` for ``x [C, d]``."""
        return x @ self._chol_inv.T if self.dense else x * self.inverse_mass.rsqrt()

    def variances(self) -> Tensor:
        """``[d]`` the diagonal of ``M^{-1}``."""
        return torch.diagonal(self.inverse_mass) if self.dense else self.inverse_mass


@dataclass(frozen=True)
class ChainState:
    """Positions of C chains with their log density and its gradient."""

    position: Tensor
    """``[C, d]`` unconstrained positions."""
    log_density: Tensor
    """``[C]`` log target density at ``position``."""
    grad: Tensor
    """``[C, d]`` its gradient."""

    def select(self, keep: Tensor, other: ChainState) -> ChainState:
        """Per chain, this state where ``keep [C]`` is true, else ``other``'s."""
        return ChainState(torch.where(keep[:, None], self.position, other.position),
                          torch.where(keep, self.log_density, other.log_density),
                          torch.where(keep[:, None], self.grad, other.grad))

    def index(self, idx: Tensor) -> ChainState:
        """The chains ``idx [C']`` (with repeats, as resampling needs)."""
        return ChainState(self.position[idx], self.log_density[idx], self.grad[idx])


@dataclass(frozen=True)
class Transition:
    """One HMC transition of every chain."""

    state: ChainState
    """The chains after the Metropolis step."""
    proposal: Tensor
    """``[C, d]`` the end points of the trajectories (accepted or not)."""
    velocity: Tensor
    """``[C, d]`` ``M^{-1} p`` at the end points (what the ChEES gradient needs)."""
    momentum: Tensor
    """``[C, d]`` ``p`` at the end points."""
    accept_prob: Tensor
    """``[C]`` Metropolis acceptance probabilities, 0 for divergent chains."""
    divergent: Tensor
    """``[C]`` bool: non-finite energy, or an energy error above :data:`MAX_ENERGY_ERROR`."""
    num_steps: int
    """Leapfrog steps taken (one batched gradient call each)."""
    energy_error: Tensor
    """``[C]`` the change of the Hamiltonian along each trajectory (``nan``/``inf`` where it broke down)."""


def hmc_step(grad_log_density: GradLogDensity, state: ChainState, *, step_size: float, num_steps: int,
             metric: Metric, generator: torch.Generator) -> Transition:
    """Leapfrog trajectories of ``num_steps`` steps for all chains, then one Metropolis test each.

    Args:
        grad_log_density: see :data:`GradLogDensity`.
        state: the current chains.
        step_size: the leapfrog step, shared by all chains.
        num_steps: leapfrog steps (>= 1), shared by all chains.
        metric: the mass matrix (:class:`Metric`).
        generator: draws momenta and the Metropolis uniforms.
    """
    momentum = metric.momentum(state.position.shape, generator)
    kinetic0 = metric.kinetic(momentum)
    position, grad = state.position, state.grad
    p = torch.add(momentum, grad, alpha=0.5 * step_size)
    for i in range(num_steps):
        position = torch.add(position, metric.velocity(p), alpha=step_size)
        log_density, grad = grad_log_density(position)
        p = torch.add(p, grad, alpha=step_size if i < num_steps - 1 else 0.5 * step_size)
    kinetic1 = metric.kinetic(p)
    energy_error = (-log_density + kinetic1) - (-state.log_density + kinetic0)
    divergent = ~torch.isfinite(energy_error) | (energy_error > MAX_ENERGY_ERROR)
    accept_prob = torch.where(divergent, torch.zeros_like(energy_error), torch.exp(-energy_error.clamp_min(0.0)))
    u = torch.rand(energy_error.shape, dtype=energy_error.dtype, generator=generator)
    accepted = u < accept_prob
    proposed = ChainState(position, log_density, grad)
    velocity = torch.where(divergent[:, None], torch.zeros_like(p), metric.velocity(p))
    return Transition(proposed.select(accepted, state), position, velocity, p, accept_prob, divergent, num_steps,
                      energy_error)


def harmonic_mean_acceptance(accept_prob: Tensor, excluded: Tensor) -> float:
    """Harmonic mean of the acceptance probabilities of the chains not ``excluded`` (0 if none).

    The harmonic mean is dominated by the worst chains, so a step size tuned on
    it keeps every chain moving (Hoffman, Radul and Sountsov 2021); divergent
    chains are left out (``excluded [C]`` bool).
    """
    a = accept_prob[~excluded]
    if a.numel() == 0 or bool((a <= 0).any()):
        return 0.0
    return float(1.0 / (1.0 / a).mean())


@dataclass
class DualAveraging:
    """Nesterov dual averaging of ``log step_size`` (Hoffman and Gelman 2014, Stan's constants).

    ``update(accept)`` moves the iterate toward ``target`` acceptance;
    ``final`` is the averaged step size to freeze after warm-up.
    """

    step_size: float
    target: float
    gamma: float = 0.05
    t0: float = 10.0
    kappa: float = 0.75

    def __post_init__(self) -> None:
        self.restart(self.step_size)

    def restart(self, step_size: float) -> None:
        """Start again from ``step_size`` (after the mass matrix changes)."""
        self.mu, self.t, self.h_bar, self.log_bar = math.log(10 * step_size), 0, 0.0, math.log(step_size)
        self.step_size = step_size

    def update(self, accept: float) -> float:
        self.t += 1
        w = 1.0 / (self.t + self.t0)
        self.h_bar = (1 - w) * self.h_bar + w * (self.target - accept)
        log_step = self.mu - math.sqrt(self.t) / self.gamma * self.h_bar
        eta = self.t ** -self.kappa
        self.log_bar = eta * log_step + (1 - eta) * self.log_bar
        self.step_size = math.exp(log_step)
        return self.step_size

    @property
    def final(self) -> float:
        return math.exp(self.log_bar)


__all__ = ["ChainState", "DualAveraging", "GradLogDensity", "MAX_ENERGY_ERROR", "Metric", "Transition",
           "harmonic_mean_acceptance", "hmc_step"]
