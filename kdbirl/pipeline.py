"""The KD-BIRL pipeline: environment and reward family in, ``Posterior`` out.

    training set (agents optimal for K prior draws)  ->  CKDELikelihood
        ->  NUTS | HMC | SVI | exact grid  ->  Posterior

The likelihood needs no planning once fitted; the only MDP solves are the
``K`` batched ones that build the training set.

Family defaults. Settings left at ``None`` (and ``KDBIRL``'s ``training_rewards``
and ``training_pairs``) take the reward family's default from
:data:`FAMILY_DEFAULTS`:

- ``linear`` (and ``features``): the paper's ``K = 100`` rewards, ``m = 1000``
  pairs, ``h' = 0.03``.
- ``nonparametric``: ``K = 1000``, ``m = 10000`` (ten pairs per reward, the
  paper's ratio) and ``h' = 0.4`` (the published code's value on grids).
  With the paper's ``K = 100`` and ``h' = 0.03`` the 16-dimensional
  likelihood is nearly piecewise constant (each reward is scored by its
  nearest training rewards): NUTS builds deep trees, and with only about six
  training rewards per goal state the posterior mean's argmax lands on the
  wrong state for some seeds. With the defaults above, on the 4x4 goal
  grid of Figure 3, the posterior-mean argmax was the target for all ten
  seeds tried, with a margin over the next state of 0.15 to 0.43, in about
  9 s of NUTS (1000 draws after 500 warm-up, about 9 gradients per draw,
  no divergences); SVI with the full-rank guide agreed. (h' = 0.4 with the
  paper's K = 100 was right for ten seeds too, but with margins down to
  0.004.) Pass the paper's values explicitly to reproduce its setting;
  ``docs/bench_inference.md`` has the measurements.
"""
from __future__ import annotations

import time
from typing import Any, Literal, Union

import pydantic
import torch

from kdbirl.demos import Agent, Demonstrations, encode_pairs, training_set
from kdbirl.envs.mdp import TabularMDP
from kdbirl.inference import grid_posterior, make_model, prior_distribution, run_mcmc, run_svi
from kdbirl.likelihood import CKDELikelihood
from kdbirl.methods import Method, MethodSettings, Problem
from kdbirl.posterior import Posterior
from kdbirl.rewards import RewardFamily
from kdbirl.likelihood.tempering import Tempering, calibrate_tempering

Bandwidth = Union[pydantic.PositiveFloat, Literal["silverman", "scott"]]

FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "linear": {"training_rewards": 100, "training_pairs": 1000, "reward_bandwidth": 0.03},
    "features": {"training_rewards": 100, "training_pairs": 1000, "reward_bandwidth": 0.03},
    "nonparametric": {"training_rewards": 1000, "training_pairs": 10000, "reward_bandwidth": 0.4},
}
"""Per reward family: the training-set size and ``h'`` used where none is given
(see the module docstring for why the nonparametric family differs)."""


def family_default(family: RewardFamily, key: str) -> Any:
    """The default of ``key`` for ``family`` (a family not listed gets the linear one)."""
    return FAMILY_DEFAULTS.get(family.name, FAMILY_DEFAULTS["linear"])[key]


class KDBIRLSettings(MethodSettings):
    """KD-BIRL's settings; defaults are the paper's where it has one.

    ``None`` means the reward family's default (:data:`FAMILY_DEFAULTS`).
    """

    inference: Literal["nuts", "hmc", "svi", "grid"] = "nuts"
    state_bandwidth: Bandwidth = 0.03
    """``h`` (variance convention), or a rule of thumb."""
    reward_bandwidth: Bandwidth | None = None
    """``h'`` (variance convention), or a rule of thumb; ``None``: the family's
    (0.03, the paper's, for linear rewards; 0.4 for nonparametric ones)."""
    reward_metric: Literal["cosine", "euclidean"] | None = None
    """``None``: the family's own (cosine for linear, Euclidean otherwise)."""
    encoding: Literal["coords_move", "onehot"] = "coords_move"
    prior: Literal["uniform", "gaussian"] = "uniform"
    prior_scale: pydantic.PositiveFloat = 1.0
    num_samples: pydantic.PositiveInt = 1000
    warmup_steps: pydantic.NonNegativeInt = 500
    num_chains: pydantic.PositiveInt = 1
    """MCMC chains, run one after another (chain ``c`` seeded ``seed + c``)."""
    target_accept_prob: float = pydantic.Field(0.8, gt=0.0, lt=1.0)
    full_mass: bool = True
    """Dense mass matrix in NUTS/HMC warm-up. The linear posterior is a thin
    wedge along the reward direction (the cosine distance ignores scale); over
    12 sampler seeds per Figure 1 problem, dense mass gave median ESS 96 and
    95 (beta = [1, 1], [-1, 1]) against 61 and 99 for a diagonal one, and 1
    against 2 runs with ESS below 30 (``docs/bench_inference.md``)."""
    init_strategy: Literal["uniform", "median", "sample"] = "uniform"
    """MCMC start: ``uniform`` in (-2, 2) unconstrained. ``median`` starts the
    linear family at the zero reward, where the cosine distance is singular."""
    max_tree_depth: pydantic.PositiveInt = 10
    hmc_step_size: pydantic.PositiveFloat = 0.1
    """HMC's initial step size (adapted in warm-up)."""
    hmc_num_steps: pydantic.PositiveInt = 10
    """HMC's trajectory length is ``hmc_step_size * hmc_num_steps`` (Pyro's convention)."""
    jit_compile: bool = False
    """Trace the potential with the PyTorch JIT (see :func:`kdbirl.inference.run_mcmc` for the trap)."""
    svi_guide: Literal["normal", "mvn", "flow"] = "mvn"
    svi_steps: pydantic.PositiveInt = 3000
    svi_lr: pydantic.PositiveFloat = 0.02
    svi_particles: pydantic.PositiveInt = 8
    grid_resolution: int = pydantic.Field(101, ge=2)
    memory_budget_mb: pydantic.PositiveInt = 512
    calibration: Literal["tempering", "none"] = "tempering"
    """``tempering`` (default): the likelihood is raised to a power ``tau``
    chosen by simulation on the prior so that credible regions have their
    nominal coverage (:mod:`kdbirl.likelihood.tempering`; the plain CKDE posterior is far
    too narrow, ``docs/calibration.md``). ``none``: the paper's plain CKDE
    posterior (``tau = 1``)."""
    calibration_sims: int = pydantic.Field(200, ge=10)
    """Simulated expert data sets behind ``tau``."""
    calibration_points: int = pydantic.Field(4096, ge=16)
    """Prior draws on which the simulated tempered posteriors are estimated."""


class KDBIRL:
    """KD-BIRL on a tabular model.

    Args:
        model: the environment's tabular model.
        family: the reward family (its box is the prior).
        training_rewards: ``K`` rewards drawn from the prior for the training
            set; ``None``: the family's default (100 linear, 1000 nonparametric).
        training_pairs: ``m`` training pairs in all; ``None``: the family's
            default (1000 linear, 10000 nonparametric).
        horizon: trajectory length of the training agents.
        agent, alpha: the training agents (``optimal`` by default).
        settings: a :class:`KDBIRLSettings`, or
        **kwargs: its fields (not both).

    Example:
        >>> kd = KDBIRL(model, LinearReward(model), horizon=8, inference="grid")
        >>> posterior = kd.fit(expert, seed=0)
    """

    def __init__(self, model: TabularMDP, family: RewardFamily, *, training_rewards: int | None = None,
                 training_pairs: int | None = None, horizon: int = 8, agent: Agent = "optimal",
                 alpha: float = 1.0, settings: KDBIRLSettings | None = None, **kwargs: Any) -> None:
        if settings is not None and kwargs:
            raise ValueError(f"settings: got a KDBIRLSettings and the fields {sorted(kwargs)}, expected one or the other")
        self.model, self.family = model, family
        self.training_rewards = family_default(family, "training_rewards") if training_rewards is None else training_rewards
        self.training_pairs = family_default(family, "training_pairs") if training_pairs is None else training_pairs
        self.horizon, self.agent, self.alpha = horizon, agent, alpha
        self.settings = settings if settings is not None else KDBIRLSettings(**kwargs)
        self.likelihood: CKDELikelihood | None = None
        self.tempering: Tempering | None = None
        """The calibrated power of the likelihood (``None``: not calibrated, ``tau = 1``)."""

    @property
    def reward_bandwidth(self) -> float | str:
        """``h'`` as configured, or the family's default."""
        s = self.settings.reward_bandwidth
        return s if s is not None else family_default(self.family, "reward_bandwidth")

    def fit_likelihood(self, *, seed: int = 0, show_progress: bool = True,
                       expert_pairs: int | None = None) -> CKDELikelihood:
        """Generate the training set and fit the CKDE (no expert data needed).

        With ``calibration: tempering`` and ``expert_pairs`` (``n``) given, also
        choose the likelihood's power for expert sets of that size
        (:meth:`calibrate`); :meth:`fit` does it for its expert's ``n``.
        """
        s = self.settings
        ts = training_set(self.model, self.family, self.training_rewards, self.training_pairs,
                          horizon=self.horizon, agent=self.agent, alpha=self.alpha, seed=seed,
                          show_progress=show_progress)
        self.likelihood = CKDELikelihood.from_training_set(
            ts, encoding=s.encoding, state_bandwidth=s.state_bandwidth, reward_bandwidth=self.reward_bandwidth,
            reward_metric=s.reward_metric or self.family.reward_metric,
            memory_budget_bytes=s.memory_budget_mb * 2**20,
        )
        self.tempering = None
        if expert_pairs is not None:
            self.calibrate(expert_pairs, seed=seed)
        return self.likelihood

    def calibrate(self, expert_pairs: int, *, seed: int = 0) -> Tempering | None:
        """Choose (and keep) the likelihood's power for expert sets of ``expert_pairs`` pairs.

        Simulates ``calibration_sims`` expert data sets from the prior on the
        fitted likelihood (:func:`kdbirl.likelihood.tempering.calibrate_tempering`); the
        training set is reused. The result is cached in ``likelihood.tempering[n]``,
        which :meth:`CKDELikelihood.save` keeps, so a saved likelihood needs no
        new simulation for an ``n`` it has seen. ``None`` with ``calibration: none``.
        """
        s = self.settings
        if s.calibration == "none":
            self.tempering = None
            return None
        if self.likelihood is None:
            raise ValueError("likelihood: not fitted yet, call fit_likelihood() first")
        self.tempering = calibrate_tempering(
            self.likelihood, self.model, self.family, expert_pairs=expert_pairs, horizon=self.horizon,
            encoding=s.encoding, agent=self.agent, alpha=self.alpha, prior=s.prior, prior_scale=s.prior_scale,
            simulations=s.calibration_sims, design_points=s.calibration_points, seed=seed,
        )
        self.likelihood.tempering[expert_pairs] = self.tempering  # saved and loaded with the likelihood
        return self.tempering

    @property
    def tau(self) -> float:
        """The power the likelihood is raised to (1 without calibration)."""
        return 1.0 if self.tempering is None else self.tempering.tau

    def fit(self, expert: Demonstrations, *, seed: int = 0, show_progress: bool = True) -> Posterior:
        """Fit the likelihood (if not yet) and infer the posterior for ``expert``.

        ``seed`` seeds the training set (when it is generated here) and the sampler.
        """
        s = self.settings
        expert.validate_for(self.model.n_states, self.model.n_actions)
        t0 = time.perf_counter()
        n = len(expert)
        if self.likelihood is None:
            self.fit_likelihood(seed=seed, show_progress=show_progress)
        lik = self.likelihood
        t_data = time.perf_counter() - t0
        if s.calibration == "none":
            self.tempering = None
        elif n in lik.tempering:  # calibrated before for this n (also when loaded from a file)
            self.tempering = lik.tempering[n]
        else:
            self.calibrate(n, seed=seed)
        lik.set_expert(encode_pairs(self.model, expert.states, expert.actions, s.encoding))
        t_fit = time.perf_counter() - t0 - t_data
        tau = self.tau

        def log_likelihood(theta: torch.Tensor) -> torch.Tensor:
            value = lik(None, theta)
            return value if tau == 1.0 else tau * value

        t1 = time.perf_counter()
        theta, weights, num_chains, diagnostics, extras = self._infer(log_likelihood, seed, show_progress)
        t_sample = time.perf_counter() - t1
        diagnostics.update(training_rewards=self.training_rewards, training_pairs=self.training_pairs,
                           state_bandwidth=lik.state_bandwidth, reward_bandwidth=lik.reward_bandwidth,
                           calibration=s.calibration, tau=tau)
        if self.tempering is not None:
            diagnostics.update({f"tempering_{k}": v for k, v in self.tempering.to_dict().items() if k != "tau"})
        return Posterior(
            method=f"kdbirl-{s.inference}", reward_samples=self.family.rewards(theta.to(torch.float64)),
            param_samples=theta, weights=weights, num_chains=num_chains, diagnostics=diagnostics,
            timings={"data": t_data, "fit": t_fit, "sample": t_sample}, extras=extras,
        )

    def _infer(self, log_likelihood, seed: int, show_progress: bool):
        """``(theta [N, d], weights [N] or None, num_chains, diagnostics, extras)``."""
        s, d = self.settings, self.family.dim
        if s.inference == "grid":
            grid = grid_posterior(log_likelihood, self.family, resolution=s.grid_resolution,
                                  prior=s.prior, prior_scale=s.prior_scale)
            diagnostics = {"grid_resolution": s.grid_resolution, "grid_points": int(grid.points.shape[0])}
            return grid.points, grid.probs, 1, diagnostics, {"grid_log_density": grid.log_density}
        model = make_model(log_likelihood, prior_distribution(self.family, s.prior, s.prior_scale))
        if s.inference == "svi":
            res = run_svi(model, guide=s.svi_guide, num_steps=s.svi_steps, lr=s.svi_lr,
                          num_particles=s.svi_particles, num_samples=s.num_samples, seed=seed,
                          show_progress=show_progress)
            return res.samples.reshape(-1, d), None, 1, res.diagnostics, {}
        res = run_mcmc(model, kernel=s.inference, num_samples=s.num_samples, warmup_steps=s.warmup_steps,
                       num_chains=s.num_chains, target_accept_prob=s.target_accept_prob, full_mass=s.full_mass,
                       init_strategy=s.init_strategy, step_size=s.hmc_step_size, num_steps=s.hmc_num_steps,
                       max_tree_depth=s.max_tree_depth, jit_compile=s.jit_compile, seed=seed,
                       show_progress=show_progress)
        return res.samples.reshape(-1, d), None, s.num_chains, res.diagnostics, {}


class KDBIRLMethod(Method):
    """KD-BIRL behind the harness's method interface (name ``kdbirl``).

    The training-set size comes from the problem (the config's ``demos``).
    """

    name = "kdbirl"
    Settings = KDBIRLSettings

    def fit(self, problem: Problem, *, seed: int = 0, show_progress: bool = True) -> Posterior:
        kd = KDBIRL(problem.model, problem.family, training_rewards=problem.training_rewards,
                    training_pairs=problem.training_pairs, horizon=problem.horizon, agent=problem.agent,
                    alpha=problem.alpha, settings=self.settings)
        return kd.fit(problem.expert, seed=seed, show_progress=show_progress)
