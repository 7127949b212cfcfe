"""BIRL (PolicyWalk) as a method of the shared harness, registered as ``birl``."""
from __future__ import annotations

from typing import ClassVar, Literal

import pydantic

from baselines.birl.policywalk import PolicyWalk
from kdbirl.methods import Method, MethodSettings, Problem
from kdbirl.posterior import Posterior


class BIRLSettings(MethodSettings):
    """PolicyWalk's settings (see :class:`~baselines.birl.policywalk.PolicyWalk`)."""

    alpha: float = pydantic.Field(1.0, gt=0, description="Boltzmann confidence of the likelihood")
    step_size: float = pydantic.Field(0.05, gt=0, description="lattice step delta of a move")
    steps: int = pydantic.Field(20_000, ge=1, description="Metropolis steps per chain, burn-in included")
    burn_in: int = pydantic.Field(2_000, ge=0, description="first steps discarded")
    thin: int = pydantic.Field(1, ge=1, description="keep every thin-th step after burn-in")
    prior: Literal["uniform", "gaussian"] = "uniform"
    prior_std: float = pydantic.Field(1.0, gt=0, description="std of the Gaussian prior")
    mode: Literal["tracked", "naive"] = "tracked"
    chains: int = pydantic.Field(1, ge=1, description="independent chains")
    init: Literal["centre", "prior"] = "centre"


class BIRLMethod(Method):
    """Bayesian IRL by PolicyWalk with policy tracking (METHODS.md section 7)."""

    name: ClassVar[str] = "birl"
    Settings: ClassVar[type[MethodSettings]] = BIRLSettings

    def fit(self, problem: Problem, *, seed: int = 0, show_progress: bool = True) -> Posterior:
        """Run PolicyWalk on ``problem.expert``; timings ``{"fit", "sample"}``."""
        s = self.settings
        walk = PolicyWalk(
            problem.model, problem.family, alpha=s.alpha, step_size=s.step_size, steps=s.steps,
            burn_in=s.burn_in, thin=s.thin, prior=s.prior, prior_std=s.prior_std, mode=s.mode,
            n_chains=s.chains, init=s.init,
        )
        return walk.run(problem.expert, seed=seed, show_progress=show_progress)
