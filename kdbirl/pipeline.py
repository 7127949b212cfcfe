"""The KD-BIRL pipeline: environment and reward family in, ``Posterior`` out.

    training set (agents optimal for K prior draws)  ->  CKDELikelihood
        ->  NUTS | HMC | SVI | exact grid  ->  Posterior

The likelihood needs no planning once fitted; the only MDP solves are the
``K`` batched ones that build the training set.
"""
from __future__ import annotations

import time
from typing import Literal, Union

import pydantic
import torch

from kdbirl.demos import Agent, Demonstrations, encode_pairs, training_set
from kdbirl.envs.mdp import TabularMDP
from kdbirl.inference import grid_posterior, make_model, prior_distribution, run_mcmc, run_svi
from kdbirl.likelihood import CKDELikelihood
from kdbirl.methods import Method, MethodSettings, Problem
from kdbirl.posterior import Posterior
from kdbirl.rewards import RewardFamily

Bandwidth = Union[pydantic.PositiveFloat, Literal["silverman", "scott"]]


class KDBIRLSettings(MethodSettings):
    """KD-BIRL's settings; defaults are the paper's where it has one."""

    inference: Literal["nuts", "hmc", "svi", "grid"] = "nuts"
    state_bandwidth: Bandwidth = 0.03
    """``h`` (variance convention), or a rule of thumb."""
    reward_bandwidth: Bandwidth = 0.03
    """``h'`` (variance convention), or a rule of thumb."""
    reward_metric: Literal["cosine", "euclidean"] | None = None
    """``None``: the family's own (cosine for linear, Euclidean otherwise)."""
    encoding: Literal["coords_move", "onehot"] = "coords_move"
    prior: Literal["uniform", "gaussian"] = "uniform"
    prior_scale: pydantic.PositiveFloat = 1.0
    num_samples: pydantic.PositiveInt = 1000
    warmup_steps: pydantic.NonNegativeInt = 500
    num_chains: pydantic.PositiveInt = 1
    target_accept_prob: float = pydantic.Field(0.8, gt=0.0, lt=1.0)
    max_tree_depth: pydantic.PositiveInt = 10
    hmc_step_size: pydantic.PositiveFloat = 0.1
    hmc_num_steps: pydantic.PositiveInt = 10
    jit_compile: bool = False
    svi_guide: Literal["normal", "mvn", "flow"] = "mvn"
    svi_steps: pydantic.PositiveInt = 3000
    svi_lr: pydantic.PositiveFloat = 0.02
    svi_particles: pydantic.PositiveInt = 8
    grid_resolution: int = pydantic.Field(101, ge=2)
    memory_budget_mb: pydantic.PositiveInt = 512


class KDBIRL:
    """KD-BIRL on a tabular model.

    Args:
        model: the environment's tabular model.
        family: the reward family (its box is the prior).
        training_rewards: ``K`` rewards drawn from the prior for the training set.
        training_pairs: ``m`` training pairs in all.
        horizon: trajectory length of the training agents.
        agent, alpha: the training agents (``optimal`` by default).
        **settings: :class:`KDBIRLSettings` fields.

    Example:
        >>> kd = KDBIRL(model, LinearReward(model), horizon=8, inference="grid")
        >>> posterior = kd.fit(expert, seed=0)
    """

    def __init__(self, model: TabularMDP, family: RewardFamily, *, training_rewards: int = 100,
                 training_pairs: int = 1000, horizon: int = 8, agent: Agent = "optimal", alpha: float = 1.0,
                 **settings) -> None:
        self.model, self.family = model, family
        self.training_rewards, self.training_pairs = training_rewards, training_pairs
        self.horizon, self.agent, self.alpha = horizon, agent, alpha
        self.settings = settings.pop("settings", None) or KDBIRLSettings(**settings)
        self.likelihood: CKDELikelihood | None = None

    def fit_likelihood(self, *, seed: int = 0, show_progress: bool = True) -> CKDELikelihood:
        """Generate the training set and fit the CKDE (no expert data needed)."""
        s = self.settings
        ts = training_set(self.model, self.family, self.training_rewards, self.training_pairs,
                          horizon=self.horizon, agent=self.agent, alpha=self.alpha, seed=seed,
                          show_progress=show_progress)
        self.likelihood = CKDELikelihood.from_training_set(
            ts, encoding=s.encoding, state_bandwidth=s.state_bandwidth, reward_bandwidth=s.reward_bandwidth,
            reward_metric=s.reward_metric or self.family.reward_metric,
            memory_budget_bytes=s.memory_budget_mb * 2**20,
        )
        return self.likelihood

    def fit(self, expert: Demonstrations, *, seed: int = 0, show_progress: bool = True) -> Posterior:
        """Fit the likelihood (if not yet) and infer the posterior for ``expert``."""
        s = self.settings
        expert.validate_for(self.model.n_states, self.model.n_actions)
        t0 = time.perf_counter()
        lik = self.likelihood or self.fit_likelihood(seed=seed, show_progress=show_progress)
        t_data = time.perf_counter() - t0
        lik.set_expert(encode_pairs(self.model, expert.states, expert.actions, s.encoding))
        t_fit = time.perf_counter() - t0 - t_data

        def log_likelihood(theta: torch.Tensor) -> torch.Tensor:
            return lik(None, theta)

        prior = prior_distribution(self.family, s.prior, s.prior_scale)
        t1 = time.perf_counter()
        weights, num_chains, extras = None, 1, {}
        if s.inference == "grid":
            grid = grid_posterior(log_likelihood, self.family, resolution=s.grid_resolution,
                                  prior=s.prior, prior_scale=s.prior_scale)
            theta, weights = grid.points, grid.probs
            diagnostics = {"grid_resolution": s.grid_resolution, "grid_points": int(grid.points.shape[0])}
            extras = {"grid_log_density": grid.log_density}
        elif s.inference in ("nuts", "hmc"):
            res = run_mcmc(make_model(log_likelihood, prior), kernel=s.inference, num_samples=s.num_samples,
                           warmup_steps=s.warmup_steps, num_chains=s.num_chains,
                           target_accept_prob=s.target_accept_prob, step_size=s.hmc_step_size,
                           num_steps=s.hmc_num_steps, max_tree_depth=s.max_tree_depth, jit_compile=s.jit_compile,
                           seed=seed, show_progress=show_progress)
            theta, num_chains, diagnostics = res.samples.reshape(-1, self.family.dim), s.num_chains, res.diagnostics
        else:
            res = run_svi(make_model(log_likelihood, prior), guide=s.svi_guide, num_steps=s.svi_steps, lr=s.svi_lr,
                          num_particles=s.svi_particles, num_samples=s.num_samples, seed=seed,
                          show_progress=show_progress)
            theta, diagnostics = res.samples.reshape(-1, self.family.dim), res.diagnostics
        t_sample = time.perf_counter() - t1
        return Posterior(
            method=f"kdbirl-{s.inference}", reward_samples=self.family.rewards(theta.to(torch.float64)),
            param_samples=theta, weights=weights, num_chains=num_chains, diagnostics=diagnostics,
            timings={"data": t_data, "fit": t_fit, "sample": t_sample}, extras=extras,
        )


class KDBIRLMethod(Method):
    """KD-BIRL behind the harness's method interface (name ``kdbirl``)."""

    name = "kdbirl"
    Settings = KDBIRLSettings

    def fit(self, problem: Problem, *, seed: int = 0, show_progress: bool = True) -> Posterior:
        kd = KDBIRL(problem.model, problem.family, training_rewards=problem.training_rewards,
                    training_pairs=problem.training_pairs, horizon=problem.horizon, agent=problem.agent,
                    alpha=problem.alpha, settings=self.settings)
        return kd.fit(problem.expert, seed=seed, show_progress=show_progress)
