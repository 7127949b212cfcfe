"""The KD-BIRL pipeline: environment and reward family in, ``Posterior`` out.

    training set (agents optimal for K prior draws)  ->  CKDELikelihood
        ->  NUTS | HMC | SVI | exact grid | ChEES-HMC | tempered SMC  ->  Posterior

The likelihood needs no planning once fitted; the only MDP solves are the
``K`` batched ones that build the training set.

Size: about 790 lines, because this is where the validated settings,
the sizing rule, the calibration, the optional second round of training rewards
(``rounds: 2``, whose rules live in ``kdbirl.likelihood.truncation``) and the
dispatch to six inference routes meet; each route itself lives in
``kdbirl.inference`` or ``kdbirl.samplers``.

Family defaults. Settings left at ``None`` take the reward family's default
from :data:`FAMILY_DEFAULTS`; ``KDBIRL``'s ``training_rewards`` and
``training_pairs`` left at ``None`` come from the sizing rule
:func:`training_set_size`, whose floors are these defaults (so the paper's
4 x 4 and 8 x 8 problems get the paper's K and m, and larger grids more pairs):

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

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, Callable, Literal, Union

import pydantic
import torch

from kdbirl.demos import (Agent, Demonstrations, TrainingSet, encode_pairs, encoding_action_dims,
                          join_training_sets, training_set)
from kdbirl.mdp.model import TabularMDP
from kdbirl.inference import GRID_MAX_DIM, grid_posterior, make_model, run_mcmc, run_svi
from kdbirl.likelihood import CKDELikelihood, cosine_distance, euclidean_distance, merge_training_pairs
from kdbirl.methods import Method, MethodSettings, Problem
from kdbirl.plugins import settings_of
from kdbirl.posterior import Posterior
from kdbirl.priors import RewardPrior
from kdbirl.reuse import memoised
from kdbirl.rewards import RewardFamily
from kdbirl.validate import check_float, check_int
from kdbirl.samplers import sample_chees, sample_smc
from kdbirl.likelihood.tempering import Tempering, calibrate_tempering, trajectory_structure
from kdbirl.likelihood.truncation import hpd_threshold, neighbour_bandwidth, truncated_prior_draws

if TYPE_CHECKING:
    from kdbirl.envs.control import ControlTask

Bandwidth = Union[pydantic.PositiveFloat, Literal["silverman", "scott"]]

FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "linear": {"training_rewards": 100, "training_pairs": 1000, "reward_bandwidth": 0.03},
    "features": {"training_rewards": 100, "training_pairs": 1000, "reward_bandwidth": 0.03},
    "nonparametric": {"training_rewards": 1000, "training_pairs": 10000, "reward_bandwidth": 0.4},
}
"""Per reward family: the training-set size and ``h'`` used where none is given
(see the module docstring for why the nonparametric family differs)."""


INFERENCE_DEFAULTS: dict[str, dict[str, Any]] = {
    "nuts": {"num_samples": 1000, "warmup_steps": 500, "num_chains": 1, "target_accept_prob": 0.8},
    "hmc": {"num_samples": 1000, "warmup_steps": 500, "num_chains": 1, "target_accept_prob": 0.8},
    "chees": {"num_samples": 100, "warmup_steps": 100, "num_chains": 128, "target_accept_prob": 0.5},
    "svi": {"num_samples": 1000},
    "smc": {"num_samples": 1000},
    "grid": {},
}
"""Per inference route: the sampler settings used where none is given. Samples
and warm-up are per chain; for SMC ``num_samples`` is the number of particles.
ChEES runs many short chains in one batch (``docs/bench_inference.md``)."""


def family_default(family: RewardFamily, key: str) -> Any:
    """The default of ``key`` for ``family`` (a family not listed gets the linear one)."""
    return FAMILY_DEFAULTS.get(family.name, FAMILY_DEFAULTS["linear"])[key]


NEIGHBOUR_REWARDS = 10
"""Training rewards that should fall inside one reward kernel (the sizing rule's K)."""
MATCHES_PER_STATE = 2.0
"""Training pairs from neighbouring rewards that should land on each state (the rule's m)."""
_SHARE_DRAWS = 4096


@dataclass(frozen=True)
class TrainingSetSize:
    """KD-BIRL's training-set size and why (:func:`training_set_size`)."""

    training_rewards: int
    """``K``."""
    training_pairs: int
    """``m``."""
    kernel_share: float
    """``f``: mean reward-kernel weight between two prior draws (the share of the
    training rewards that inform any one reward)."""
    kernel_cells: float
    """States one state kernel spans (1 when ``sqrt(h)`` is below the grid spacing)."""


def reward_kernel_share(family: RewardFamily, reward_bandwidth: float, metric: str) -> float:
    """``f = E[exp(-d_r(theta, theta')^2 / (2 h'))]`` for independent prior draws.

    A Monte Carlo mean over 4096 pairs drawn with a fixed seed (deterministic).
    """
    gen = torch.Generator().manual_seed(0)
    a, b = family.sample_prior(_SHARE_DRAWS, gen), family.sample_prior(_SHARE_DRAWS, gen)
    dist = cosine_distance if metric == "cosine" else euclidean_distance
    d = dist(a[:, None, :], b[:, None, :]).reshape(-1)
    return float(torch.exp(-d.pow(2) / (2.0 * reward_bandwidth)).mean())


def training_set_size(family: RewardFamily, model: TabularMDP, *, reward_bandwidth: float, state_bandwidth: float,
                      metric: str, agent: Agent = "optimal",
                      matches_per_state: float = MATCHES_PER_STATE,
                      neighbour_rewards: float = NEIGHBOUR_REWARDS) -> TrainingSetSize:
    """The sizing rule for K and m that keeps the CKDE informed as the grid grows.

    The likelihood scores an expert pair ``(s, a)`` under a reward ``R`` by the
    training pairs at ``(s, a)`` (within the state kernel) from the training
    rewards near ``R`` (within the reward kernel). With ``f`` the share of
    training rewards inside one reward kernel (:func:`reward_kernel_share`,
    a function of the family's dimension ``d``, its box, the metric and
    ``h'``) and ``c`` the states one state kernel spans
    (``max(1, (2 sqrt(h))^2)`` on unit-spaced 2-D coordinates):

    - ``K = max(K_family, ceil(N / f))``: enough rewards that about ``N``
      inform any one reward; ``N = neighbour_rewards``, by default
      :data:`NEIGHBOUR_REWARDS` (10);
    - ``m = max(m_family, ceil(M * S * A_eff / (f * c)))``:
      enough pairs that each state (and, for Boltzmann agents, each of its
      ``A_eff = A`` actions; 1 for optimal agents, whose action a state and a
      nearby reward fix) receives about ``M`` pairs from those rewards;
      ``M = matches_per_state``, by default :data:`MATCHES_PER_STATE` (2).
      A larger ``M`` (or ``N``) lowers the noise of the CKDE's estimate at
      each expert pair; KD-BIRL's settings ``training_matches`` and
      ``training_neighbours`` set them per config.

    ``K_family, m_family`` are the family's floors (:data:`FAMILY_DEFAULTS`,
    the paper's 100 and 1000 for feature families), so on the paper's 4 x 4 and
    8 x 8 linear problems the rule gives the paper's values. The nonparametric
    family is not sized by the rule: its S-dimensional reward kernel has no
    neighbours at any affordable K (``f`` is about 1e-6 on 8 x 8), so it keeps
    its floors. ``docs/scale.md`` has the measurements behind the constants.
    """
    matches_per_state = check_float("training_matches", matches_per_state, low=0.0, low_open=True)
    neighbour_rewards = check_float("training_neighbours", neighbour_rewards, low=0.0, low_open=True)
    K0, m0 = family_default(family, "training_rewards"), family_default(family, "training_pairs")
    cells = max(1.0, 4.0 * state_bandwidth)
    if family.name == "nonparametric":
        return TrainingSetSize(K0, m0, math.nan, cells)
    f = reward_kernel_share(family, reward_bandwidth, metric)
    actions = model.n_actions if agent == "boltzmann" else 1
    K = max(K0, math.ceil(neighbour_rewards / f))
    m = max(m0, math.ceil(matches_per_state * model.n_states * actions / (f * cells)))
    return TrainingSetSize(K, m, f, cells)


class KDBIRLSettings(MethodSettings):
    """KD-BIRL's settings; defaults are the paper's where it has one.

    ``None`` means the reward family's default (:data:`FAMILY_DEFAULTS`) or, for the sampler
    settings, the inference route's (:data:`INFERENCE_DEFAULTS`, see :meth:`sampler`).
    """

    inference: Literal["nuts", "hmc", "svi", "grid", "chees", "smc"] = "smc"
    """``smc`` (default: adaptive tempered SMC with random-walk moves, with the log
    evidence) and ``chees`` (ChEES-HMC, many chains as one batch) are
    :mod:`kdbirl.samplers`; ``nuts`` is Pyro's NUTS, one chain after another (the
    paper's sampler, which the main-job configs name). Why SMC: on Figure 1 it was
    about 800x NUTS in effective samples per second and the only route that kept
    KD-BIRL's total time below BIRL's in the size sweep; it needs no step size, so
    the wedge-shaped linear posterior cannot stall it, and it finds every mode of
    a multimodal posterior in proportion (``docs/bench_inference.md``)."""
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
    prior_centre: list[float] | None = None
    """Centre of the Gaussian prior; ``None``: the box centre (:class:`~kdbirl.priors.RewardPrior`)."""
    num_samples: pydantic.PositiveInt | None = None
    """Draws per chain (SVI: draws; SMC: particles); ``None``: the route's default (:data:`INFERENCE_DEFAULTS`)."""
    warmup_steps: pydantic.NonNegativeInt | None = None
    """Warm-up iterations per chain; ``None``: the route's default."""
    num_chains: pydantic.PositiveInt | None = None
    """MCMC chains; NUTS/HMC run them one after another (chain ``c`` seeded
    ``seed + c``), ChEES as one batch (at least 2). ``None``: 1 for NUTS/HMC, 128 for ChEES."""
    target_accept_prob: float | None = pydantic.Field(None, gt=0.0, lt=1.0)
    """NUTS/HMC: mean acceptance (0.8); ChEES: harmonic mean over chains (0.5)."""
    smc_target_ess: float = pydantic.Field(0.5, gt=0.0, lt=1.0)
    """SMC: the ESS fraction kept at each temperature step."""
    smc_kernel: Literal["hmc", "rwm"] = "rwm"
    """SMC's moves: random walk with the population covariance (no gradients) or HMC."""
    smc_mcmc_steps: pydantic.PositiveInt = 10
    """SMC: moves per temperature."""
    full_mass: bool = True
    """Dense mass matrix in NUTS/HMC/ChEES warm-up. The linear posterior is a thin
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
    training_matches: pydantic.PositiveFloat = MATCHES_PER_STATE
    """The sizing rule's ``M`` (:func:`training_set_size`): training pairs from neighbouring
    rewards that should land on each state; used only where ``K`` or ``m`` is ``auto``."""
    training_neighbours: pydantic.PositiveFloat = NEIGHBOUR_REWARDS
    """The sizing rule's ``N``: training rewards that should fall inside one reward kernel."""
    likelihood: Literal["joint", "conditional"] = "joint"
    """``joint`` (default): the paper's ``p(s, a | R)`` (eq. 3), which also scores where the
    expert's states lie. ``conditional``: each expert pair scores the state-conditional action
    density ``p(a | s, R) = sum_j K_s K_a K_r / sum_j K_s K_r`` (METHODS.md section 14), what the
    expert chose rather than where it happened to be. The default is the measured one: on issue 27's
    32 x 32 one-trajectory problem (20 expert seeds) the tempered joint had mean nEVD 0.109 (8 / 20
    seeds above 0.01), the tempered conditional 0.166 (12 / 20), though the conditional fixes the
    right-wall case the issue names (``docs/calibration.md``)."""
    repeats: Literal["count", "once"] | None = None
    """``count``: every expert pair is a factor of the likelihood. ``once``: each trajectory's
    distinct ``(s, a)`` is scored once (a trajectory that stays in a corner repeats one pair many
    times), in the calibration's simulated experts too. ``None`` (default): ``once`` for the optimal
    agent, whose choice in a state is the same every time it returns there (a repeat tells nothing
    new), ``count`` for the Boltzmann agent, whose every choice is a fresh draw. Measured in
    ``docs/calibration.md`` ("Repeated pairs"): on the slip grid ``once`` passes SBC where
    ``count`` fails."""
    calibration: Literal["tempering", "none"] = "tempering"
    """``tempering`` (default): the likelihood is raised to a power ``tau``
    chosen by simulation on the prior so that credible regions have their
    nominal coverage (:mod:`kdbirl.likelihood.tempering`; the plain CKDE posterior is far
    too narrow, ``docs/calibration.md``). ``none``: the paper's plain CKDE
    posterior (``tau = 1``)."""
    calibration_sims: int = pydantic.Field(200, ge=10)
    """Simulated expert data sets behind ``tau``. With 200 the power chosen for one
    likelihood moves by about +-20 % with the simulation seed, with 500 by about +-6 %,
    but 500 costs about four times as much (0.9 s against 0.23 s of a whole 4 x 4 KD-BIRL
    run), which is the difference between KD-BIRL below BIRL's time and 2-4x above it in
    the size sweep; the SBC acceptance runs pass with either on three of the problems
    tried (``docs/calibration.md``). Raise it where the calibration's own noise matters more."""
    calibration_points: int = pydantic.Field(4096, ge=16)
    """Prior draws on which the simulated tempered posteriors are estimated."""
    calibration_truths: Literal["prior", "training", "fresh"] | None = None
    """``None`` (default): ``training`` for the joint density, ``fresh`` for the conditional one.
    ``training``: the training agents are the first ``min(J, K)`` simulated
    experts (truth the agent's reward, data its first ``n`` training pairs), each scored by the
    CKDE without its own pairs (leave-one-out, either ``likelihood``), which saves their solves and rollouts
    (:func:`kdbirl.likelihood.tempering.training_simulations`; where the agents have fewer than
    ``n`` pairs, none), and the other truths are drawn from a stream independent of the training
    set's. ``fresh``: all ``J`` truths from that independent stream, solved and rolled out (no agent
    serves). The conditional density defaults to it: its leave-one-out rows (one per pair and agent,
    never shared between sets) doubled its calibration's set sums where solves are cheap (32 x 32:
    calibration 0.8 -> 1.6 s), while at l = 64 the agents saved 0.8 s of 3.8 s (``docs/calibration.md``),
    and its measured figures were calibrated so. ``prior``: all ``calibration_sims`` truths are prior draws, solved and rolled out for
    the calibration, from the fit's seed, which also seeds the training set: the first ``K``
    truths are then the training rewards themselves, scored with their own agents' pairs, an
    optimistic calibration (tau 0.025 instead of about 0.016 at l = 64). It was the default
    until the SBC acceptance runs had passed with ``training`` (``docs/calibration.md``, "The
    l = 64 calibration's cost"), and stays for reproducing the figures measured with it."""

    rounds: Literal[1, 2] = 1
    """``1`` (default): one training set of ``K`` prior draws. ``2``: after the first round's
    posterior, ``second_round_rewards`` more training rewards are drawn from the prior restricted
    to the first posterior's highest-density region holding ``truncation_mass`` of it (Deistler
    et al. 2022's truncation), their agents solved and rolled out as the first round's, and the
    CKDE refitted and recalibrated on the union; the posterior is the prior times the tempered
    union CKDE (:mod:`kdbirl.likelihood.truncation`; measured in ``docs/calibration.md``,
    "Second round of training rewards"). On issue 27's 32 x 32 one-trajectory problem (20 expert
    seeds) it halved the joint's mean nEVD (0.109 to 0.055, 8 to 4 seeds above 0.01) and took the
    conditional's from 0.166 to 0.015 (1 / 20), at 1.7-2.3x a one-round fit's cost. SBC passes on the
    problems run, but on Figure 1 with Boltzmann experts the posterior's direction is wider than
    asked (MRL 0.74-0.79 against 0.8), so it stays off by default."""
    truncation_mass: float = pydantic.Field(0.999, gt=0.0, lt=1.0)
    """``rounds: 2``: the share of the first posterior the truncated region holds (TSNPE's
    ``1 - epsilon``; it used ``epsilon = 1e-4`` with 10^4-10^5 posterior draws, and 1e-3 is the
    finest quantile 1000 SMC particles resolve)."""
    second_round_rewards: pydantic.PositiveInt | None = None
    """``rounds: 2``: ``K_2``, the second round's training rewards; ``None``: the first round's ``K``.
    Each gets the first round's pairs per reward (``ceil(m K_2 / K)`` pairs in all)."""
    second_round_bandwidth: Literal["neighbours", "keep"] | Annotated[
        float, pydantic.Field(gt=0.0, allow_inf_nan=False)] = "neighbours"
    """``rounds: 2``: the union's ``h'``. ``neighbours`` (default): the narrower ``h'`` at which a
    second-round reward has as many training rewards within one kernel as a first-round reward
    had (:func:`kdbirl.likelihood.truncation.neighbour_bandwidth`: the sizing rule's neighbour
    count kept on the denser design); ``keep``: the first round's; or a number."""

    second_round_calibration: Literal["prior", "region"] = "prior"
    """``rounds: 2``: how the union's power is calibrated. ``prior`` (default): truths from the
    whole prior (the first round's agents left out one at a time, and fresh draws), the posterior
    the prior times the tempered union CKDE. ``region``: the truncated problem's calibration (TSNPE's
    view, in which the truncated prior is round 2's prior): truths and design points are prior
    draws inside the region, and the posterior is restricted to the region."""

    @pydantic.model_validator(mode="after")
    def _chees_needs_two_chains(self) -> KDBIRLSettings:
        if self.inference == "chees" and self.num_chains is not None and self.num_chains < 2:
            raise ValueError(f"num_chains: got {self.num_chains}, expected at least 2 for inference 'chees'")
        return self

    def sampler(self, key: str) -> Any:
        """``key`` as set, or the inference route's default (:data:`INFERENCE_DEFAULTS`)."""
        value = getattr(self, key)
        return value if value is not None else INFERENCE_DEFAULTS[self.inference][key]


class KDBIRL:
    """KD-BIRL on a tabular model.

    Args:
        model: the environment's tabular model.
        family: the reward family (its box is the prior).
        training_rewards: ``K`` rewards drawn from the prior for the training
            set; ``None``: the sizing rule (:func:`training_set_size`; the
            paper's 100 on its linear problems, 1000 nonparametric).
        training_pairs: ``m`` training pairs in all; ``None``: the sizing rule
            (the paper's 1000 on its linear problems up to 8 x 8, 10000
            nonparametric, about ``2 S / f`` beyond).
        horizon: trajectory length of the training agents.
        agent, alpha: the training agents (``optimal`` by default).
        settings: a :class:`KDBIRLSettings` (or a mapping of its fields), or
        **kwargs: its fields (not both).

    Raises:
        ValueError: one line naming the first argument or setting that is invalid.

    Example:
        >>> kd = KDBIRL(model, LinearReward(model), horizon=8, inference="grid")
        >>> posterior = kd.fit(expert, seed=0)
    """

    def __init__(self, model: TabularMDP, family: RewardFamily, *, training_rewards: int | None = None,
                 training_pairs: int | None = None, horizon: int = 8, agent: Agent = "optimal",
                 alpha: float = 1.0, settings: KDBIRLSettings | None = None, simulator: ControlTask | None = None,
                 **kwargs: Any) -> None:
        if settings is not None and kwargs:
            raise ValueError(f"settings: got a KDBIRLSettings and the fields {sorted(kwargs)}, expected one or the other")
        if agent not in ("optimal", "boltzmann"):
            raise ValueError(f"agent: got {agent!r}, expected 'optimal' or 'boltzmann'")
        self.model, self.family = model, family
        self.simulator = simulator
        """A control task (:mod:`kdbirl.envs.control`): training agents act in it and the CKDE is on
        continuous ``(observation, action)`` pairs (observations scaled to its unit box)."""
        self.horizon = check_int("horizon", horizon, minimum=1)
        self.agent, self.alpha = agent, check_float("alpha", alpha, low=0.0, low_open=True)
        self.settings = settings_of(KDBIRLSettings, settings if settings is not None else kwargs)
        self.sizing: TrainingSetSize | None = None
        if training_rewards is None or training_pairs is None:
            self.sizing = self._sizing_rule()
        self.training_rewards = (self.sizing.training_rewards if training_rewards is None
                                 else check_int("training_rewards", training_rewards, minimum=1))
        self.training_pairs = (self.sizing.training_pairs if training_pairs is None
                               else check_int("training_pairs", training_pairs, minimum=1))
        self.likelihood: CKDELikelihood | None = None
        self.training_data: TrainingSet | None = None
        """The tabular training set :meth:`fit_likelihood` built the likelihood from (``None``
        before, or on a control task); the calibration's ``calibration_truths: training`` reads it."""
        self.tempering: Tempering | None = None
        """The calibrated power of the likelihood (``None``: not calibrated, ``tau = 1``)."""
        self.reused_s = {"data": 0.0, "fit": 0.0}
        """Seconds that :mod:`kdbirl.reuse` saved in the last fit: building the training set
        (``data``) and calibrating (``fit``), as they took when first done."""
        self.first_round: tuple[CKDELikelihood, TrainingSet] | None = None
        """``rounds: 2``: the first round's likelihood and training set (each fit's first round
        starts from them; :attr:`likelihood` and :attr:`training_data` then hold the union's)."""
        self._prior_agents: int | None = None  # the calibration's training truths: the first this many agents
        self._region: Callable[[torch.Tensor], torch.Tensor] | None = None  # rounds: 2, region calibration
        self._check_start()
        if self.settings.rounds == 2 and simulator is not None:
            raise ValueError("rounds: got 2, expected 1 on a control task (the second round's agents are "
                             "tabular training agents)")

    def _sizing_rule(self) -> TrainingSetSize:
        """:func:`training_set_size` for these settings (a rule-of-thumb ``h'`` or ``h``
        counts as the family's default ``h'`` and the paper's ``h = 0.03``: they are
        only known once the training set exists)."""
        s = self.settings
        h_r = s.reward_bandwidth if isinstance(s.reward_bandwidth, float) else family_default(self.family,
                                                                                            "reward_bandwidth")
        h_s = s.state_bandwidth if isinstance(s.state_bandwidth, float) else 0.03
        return training_set_size(self.family, self.model, reward_bandwidth=h_r, state_bandwidth=h_s,
                                 metric=s.reward_metric or self.family.reward_metric, agent=self.agent,
                                 matches_per_state=s.training_matches, neighbour_rewards=s.training_neighbours)

    def _check_start(self) -> None:
        """Reject a grid posterior over more parameters than it can enumerate, and a sampler
        start where the reward distance is undefined (the box's centre is the zero vector for
        the usual symmetric box under the cosine)."""
        s = self.settings
        if s.inference == "grid" and self.family.dim > GRID_MAX_DIM:
            raise ValueError(f"inference: got 'grid', expected another inference for the {self.family.name} "
                             f"family's {self.family.dim} parameters (the grid takes at most {GRID_MAX_DIM})")
        if s.inference in ("nuts", "hmc") and s.init_strategy == "median":
            centre = (self.family.low + self.family.high) / 2
            if not bool(self.family.distance_defined(centre[None], s.reward_metric or self.family.reward_metric)[0]):
                raise ValueError(f"init_strategy: got 'median', expected 'uniform' or 'sample' for this prior box: "
                                 f"its median {centre.tolist()} is where the reward distance is undefined")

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
        Inside :func:`kdbirl.reuse.reusing` a training set built before from the
        same inputs (model or control task, family, ``K``, ``m``, horizon, agent,
        ``alpha``, ``seed``) is reused instead of drawn again.
        """
        s = self.settings
        kernel = self._kernel_options(self.reward_bandwidth)
        self.first_round = None
        sizes = dict(horizon=self.horizon, agent=self.agent, alpha=self.alpha, seed=seed)
        if self.simulator is not None:
            self._check_continuous()
            sim = self.simulator
            key = ("control", sim, self.family, self.training_rewards, self.training_pairs, sizes)
            built = memoised("training_set", key, lambda: sim.training_set(
                self.family, self.training_rewards, self.training_pairs, **sizes, show_progress=show_progress))
            ts = built.value
            inputs = sim.encode(ts.pairs.observations, ts.pairs.actions, s.encoding)
            self.likelihood = CKDELikelihood.from_merged(
                merge_training_pairs(inputs, ts.reward_params, ts.reward_index), **kernel)
            self.training_data = None
        else:
            key = ("tabular", self.model, self.family, self.training_rewards, self.training_pairs, sizes)
            built = memoised("training_set", key, lambda: training_set(
                self.model, self.family, self.training_rewards, self.training_pairs, **sizes,
                show_progress=show_progress))
            self.likelihood = CKDELikelihood.from_training_set(built.value, **kernel)
            self.training_data = built.value
        self.reused_s = {"data": built.built_s if built.reused else 0.0, "fit": 0.0}
        self.tempering = None
        if expert_pairs is not None:
            self.calibrate(expert_pairs, seed=seed)
        return self.likelihood

    def _kernel_options(self, reward_bandwidth: float | str) -> dict[str, Any]:
        """The CKDE's keyword arguments for these settings with the reward bandwidth ``reward_bandwidth``."""
        s = self.settings
        return dict(encoding=s.encoding, state_bandwidth=s.state_bandwidth, reward_bandwidth=reward_bandwidth,
                    reward_metric=s.reward_metric or self.family.reward_metric,
                    memory_budget_bytes=s.memory_budget_mb * 2**20, conditional=s.likelihood == "conditional",
                    action_dims=encoding_action_dims(
                        self.model if self.simulator is None else self.simulator.dynamics, s.encoding))

    def _check_continuous(self) -> None:
        if self.settings.calibration != "none":
            raise ValueError(f"calibration: got {self.settings.calibration!r}, expected 'none' on a control task "
                             "(the tempering simulation draws tabular experts, not continuous ones)")

    def _expert_inputs(self, expert: Demonstrations) -> torch.Tensor:
        """``[n, d_x]`` the expert's pairs encoded as the training pairs are."""
        enc = self.settings.encoding
        if self.simulator is None:
            return encode_pairs(self.model, expert.states, expert.actions, enc)
        if expert.observations is None:
            raise ValueError("demonstrations.observations: got None, expected the continuous states of the "
                             "expert's pairs on a control task")
        return self.simulator.encode(expert.observations, expert.actions, enc)

    def _scored_inputs(self, expert: Demonstrations) -> torch.Tensor:
        """The encoded expert pairs the likelihood scores: all of them, or (``repeats: once``) each
        trajectory's distinct pairs once."""
        inputs = self._expert_inputs(expert)
        if self.repeats == "once":
            keyed = torch.cat([expert.trajectory_ids[:, None].to(inputs.dtype), inputs], 1)
            inputs = torch.unique(keyed, dim=0)[:, 1:]
        return inputs

    def calibrate(self, expert_pairs: int, *, seed: int = 0,
                  trajectory_lengths: tuple[int, ...] | None = None) -> Tempering | None:
        """Choose (and keep) the likelihood's power for expert sets of ``expert_pairs`` pairs.

        Simulates ``calibration_sims`` expert data sets from the prior on the
        fitted likelihood (:func:`kdbirl.likelihood.tempering.calibrate_tempering`); the
        training set is reused. The result is cached in ``likelihood.tempering[n]``,
        which :meth:`CKDELikelihood.save` keeps, so a saved likelihood needs no
        new simulation for an ``n`` it has seen. Inside :func:`kdbirl.reuse.reusing`
        a power calibrated before for an equal likelihood (training data and
        hyperparameters), model, family and these options is reused.
        ``None`` with ``calibration: none``.

        ``trajectory_lengths``: the real expert's trajectory lengths where they are not the
        default protocol's (:func:`kdbirl.likelihood.tempering.trajectory_structure`; :meth:`fit`
        passes them), so that the simulated experts have the same dependence within trajectories.
        """
        s = self.settings
        if s.calibration == "none":
            self.tempering = None
            return None
        if self.likelihood is None:
            raise ValueError("likelihood: not fitted yet, call fit_likelihood() first")
        options = dict(expert_pairs=expert_pairs, horizon=self.horizon, encoding=s.encoding, agent=self.agent,
                       alpha=self.alpha, prior=s.prior, prior_scale=s.prior_scale, prior_centre=s.prior_centre,
                       simulations=s.calibration_sims,
                       design_points=s.calibration_points, seed=seed)
        if trajectory_lengths is not None:
            options["trajectory_lengths"] = tuple(trajectory_lengths)
        if self.repeats != "count":
            options["repeats"] = self.repeats
        truths = self.calibration_truths
        if truths == "fresh":  # the independent stream, no agent as a truth
            options["training_agents"] = 0
        elif self._prior_agents is not None:  # rounds: 2: only the first round's agents are prior draws
            options["training_agents"] = self._prior_agents
        lik = self.likelihood
        training = self.training_data if truths != "prior" and self.simulator is None else None
        if self._region is not None:  # rounds: 2, the truncated problem (a callable: not memoised)
            self.tempering = calibrate_tempering(lik, self.model, self.family, **options, training=training,
                                                 region=self._region)
            self.likelihood.tempering[expert_pairs] = self.tempering
            return self.tempering
        key = (lik.defining_state(), self.model, self.family, options, training is not None)
        built = memoised("tempering", key, lambda: calibrate_tempering(lik, self.model, self.family, **options,
                                                                       training=training))
        self.tempering = built.value
        self.reused_s["fit"] += built.built_s if built.reused else 0.0
        if trajectory_lengths is None:  # the cache by n holds the default protocol's powers only
            self.likelihood.tempering[expert_pairs] = self.tempering  # saved and loaded with the likelihood
        return self.tempering

    @property
    def repeats(self) -> str:
        """How repeated expert pairs count: the setting, or its default for the agent model."""
        return self.settings.repeats or ("once" if self.agent == "optimal" else "count")

    @property
    def calibration_truths(self) -> str:
        """The calibration's truth protocol in force: the setting, or its default for the likelihood."""
        s = self.settings
        return s.calibration_truths or ("fresh" if s.likelihood == "conditional" else "training")

    @property
    def tau(self) -> float:
        """The power the likelihood is raised to (1 without calibration)."""
        return 1.0 if self.tempering is None else self.tempering.tau

    def fit(self, expert: Demonstrations, *, seed: int = 0, show_progress: bool = True) -> Posterior:
        """Fit the likelihood (if not yet) and infer the posterior for ``expert``.

        ``seed`` seeds the training set (when it is generated here) and the sampler.
        With ``rounds: 2`` a second round follows (:meth:`_fit_two_rounds`).
        """
        if self.settings.rounds == 2:
            return self._fit_two_rounds(expert, seed=seed, show_progress=show_progress)
        return self._fit_round(expert, seed=seed, show_progress=show_progress)

    def _fit_two_rounds(self, expert: Demonstrations, *, seed: int, show_progress: bool) -> Posterior:
        """Round 1 as :meth:`fit` with ``rounds: 1``; then the truncated second round and the union's posterior.

        The region is the first posterior's highest-density set holding ``truncation_mass``
        (:func:`~kdbirl.likelihood.truncation.hpd_threshold` on ``log prior + tau_1 log L_1`` at its
        points); ``K_2`` prior draws inside it (:func:`~kdbirl.likelihood.truncation.truncated_prior_draws`,
        from a stream of their own) get agents solved and rolled out as the first round's
        (:func:`kdbirl.demos.training_set` with ``reward_params``, the first round's pairs per reward);
        the CKDE is refitted on the union (``second_round_bandwidth``'s ``h'``) and its power
        recalibrated with truths from the prior: the first round's agents (left out one at a
        time, ``calibration_truths: training``) and fresh prior draws, never the second round's
        agents, which are not prior draws. The posterior is the prior times the tempered union CKDE.
        """
        s = self.settings
        t0 = time.perf_counter()
        if self.first_round is not None:  # a later fit: its first round is the first round's CKDE again
            self.likelihood, self.training_data = self.first_round
        self._prior_agents = None
        first = self._fit_round(expert, seed=seed, show_progress=show_progress)
        lik1, train1 = self.likelihood, self.training_data
        if train1 is None:
            raise ValueError("rounds: got 2, expected 1 for a likelihood without its training set (a loaded "
                             "CKDE; fit_likelihood() builds one)")
        self.first_round = (lik1, train1)
        tau1, t1 = self.tau, time.perf_counter()
        log_density, prior = self.log_posterior_density(), self.reward_prior()  # log prior + tau_1 log L_1
        threshold = hpd_threshold(log_density(first.param_samples), first.weights, s.truncation_mass)
        K1 = int(train1.reward_params.shape[0])
        K2 = s.second_round_rewards or K1
        m2 = math.ceil(len(train1) * K2 / K1)
        draw_seed, rollout_seed = second_round_seeds(seed)
        gen = torch.Generator().manual_seed(draw_seed)
        if prior.kind == "uniform":  # the family's draws, as the training set's (none where d_r is undefined)
            def propose(b: int) -> torch.Tensor:
                return self.family.sample_prior(b, generator=gen)
        else:
            def propose(b: int) -> torch.Tensor:
                return prior.sample(b, generator=gen)
        params2, share = truncated_prior_draws(log_density, propose, K2, threshold)
        train2 = training_set(self.model, self.family, K2, m2, horizon=self.horizon, agent=self.agent,
                              alpha=self.alpha, seed=rollout_seed, reward_params=params2, show_progress=show_progress)
        union = join_training_sets([train1, train2])
        h1, metric = lik1.reward_bandwidth, s.reward_metric or self.family.reward_metric
        if s.second_round_bandwidth == "neighbours":
            h2 = neighbour_bandwidth(train1.reward_params, params2, h1, metric)
        else:
            h2 = h1 if s.second_round_bandwidth == "keep" else float(s.second_round_bandwidth)
        t2 = time.perf_counter()
        self.likelihood = CKDELikelihood.from_training_set(union, **self._kernel_options(h2))
        self.training_data = union
        t3 = time.perf_counter()
        self._prior_agents = K1
        if s.second_round_calibration == "region":
            def region(theta: torch.Tensor) -> torch.Tensor:
                return log_density(theta) >= threshold

            self._region = region
        try:
            post = self._fit_round(expert, seed=seed, show_progress=show_progress)
        finally:
            self._prior_agents, self._region = None, None
        post.diagnostics.update(
            rounds=2, first_round_tau=tau1, first_round_reward_bandwidth=h1, truncation_mass=s.truncation_mass,
            truncation_threshold=threshold, truncation_prior_share=share, second_round_rewards=K2,
            second_round_pairs=len(train2))
        for key in ("data", "fit", "sample"):
            post.timings[key] = post.timings.get(key, 0.0) + first.timings.get(key, 0.0)
        post.timings["data"] += t2 - t1  # the region, the draws and the second round's agents
        post.timings["fit"] += t3 - t2  # the union's CKDE
        post.timings["first_round"] = t1 - t0
        return post

    def _fit_round(self, expert: Demonstrations, *, seed: int, show_progress: bool) -> Posterior:
        """One round: the likelihood (fitted here if not yet), its power, and the posterior."""
        s = self.settings
        expert.validate_for(self.model.n_states, self.model.n_actions)
        t0 = time.perf_counter()
        n = len(expert)
        if self.simulator is not None:
            self._check_continuous()
        if self.likelihood is None:
            self.fit_likelihood(seed=seed, show_progress=show_progress)
        else:
            self.reused_s = {"data": 0.0, "fit": 0.0}
        lik = self.likelihood
        t_data = time.perf_counter() - t0
        structure = trajectory_structure(expert, self.horizon)  # None: the default protocol's
        if s.calibration == "none":
            self.tempering = None
        elif n in lik.tempering and structure is None:  # calibrated before for this n (also when loaded from a file)
            self.tempering = lik.tempering[n]
        else:  # another trajectory structure: the cache by n does not know it (kdbirl.reuse's key does)
            self.calibrate(n, seed=seed, trajectory_lengths=structure)
        lik.set_expert(self._scored_inputs(expert))
        t_fit = time.perf_counter() - t0 - t_data
        tau = self.tau
        t1 = time.perf_counter()
        theta, weights, num_chains, diagnostics, extras = self._infer(self.log_likelihood(), seed, show_progress)
        t_sample = time.perf_counter() - t1
        diagnostics.update(training_rewards=self.training_rewards, training_pairs=self.training_pairs,
                           state_bandwidth=lik.state_bandwidth, reward_bandwidth=lik.reward_bandwidth,
                           calibration=s.calibration, tau=tau, likelihood=s.likelihood)
        if lik.uncovered_states is not None:
            diagnostics["uncovered_states"] = int(lik.uncovered_states.shape[0])
        if self.tempering is not None:
            diagnostics.update({f"tempering_{k}": v for k, v in self.tempering.to_dict().items() if k != "tau"})
        return Posterior(
            method=f"kdbirl-{s.inference}", param_samples=theta, **self._reward_samples(theta), weights=weights, num_chains=num_chains, diagnostics=diagnostics,
            timings={"data": t_data, "fit": t_fit, "sample": t_sample,
                     **{f"{k}_reused": v for k, v in self.reused_s.items()}}, extras=extras,
        )

    def log_likelihood(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """The log-likelihood every inference route sees, ``theta [B, d] -> [B]`` (or ``[d] -> []``).

        ``tau log L(theta)`` on the fitted likelihood's cached expert set (``tau`` =
        :attr:`tau`, 1 without calibration), ``-inf`` where the reward distance is
        undefined (the zero reward under the cosine, whose clamped distance scores every
        training reward alike). :meth:`fit` builds it after setting the expert; the
        benchmarks call it on a likelihood whose expert set and ``tau`` are set.
        """
        if self.likelihood is None:
            raise ValueError("likelihood: not fitted yet, call fit_likelihood() first")
        lik, tau, region = self.likelihood, self.tau, self._region
        metric = self.settings.reward_metric or self.family.reward_metric

        def log_likelihood(theta: torch.Tensor) -> torch.Tensor:
            ll = lik(None, theta)
            if tau != 1.0:
                ll = tau * ll
            defined = self.family.distance_defined(theta.detach(), metric)
            if region is not None:  # rounds: 2 with the region's calibration: the posterior inside it
                inside = region(theta.detach().reshape(-1, theta.shape[-1])).reshape(defined.shape)
                defined = defined & inside
            return ll if bool(defined.all()) else torch.where(defined, ll, torch.full_like(ll, -math.inf))

        return log_likelihood

    def log_posterior_density(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """The unnormalised log posterior ``log prior + tau log L``, ``theta [B, d] -> [B]``, without a
        gradient and in blocks of 4096 (the second round's region is a level set of it,
        :meth:`_fit_two_rounds`)."""
        log_likelihood, prior = self.log_likelihood(), self.reward_prior()

        def log_density(theta: torch.Tensor) -> torch.Tensor:
            theta = theta.detach().to(torch.float64)
            with torch.no_grad():
                return torch.cat([log_likelihood(b) + prior.log_prob(b) for b in theta.split(4096)])

        return log_density

    def _reward_samples(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        """The posterior's rewards: a basis for families linear in theta (kept lazy), else samples."""
        basis = self.family.basis
        if basis is not None:
            return {"reward_basis": basis}
        return {"reward_samples": self.family.rewards(theta.to(torch.float64))}

    def reward_prior(self) -> RewardPrior:
        """The settings' prior over the family's parameters (the one object every method builds)."""
        s = self.settings
        return RewardPrior.from_family(self.family, s.prior, s.prior_scale, s.prior_centre)

    def _infer(self, log_likelihood, seed: int, show_progress: bool):
        """``(theta [N, d], weights [N] or None, num_chains, diagnostics, extras)``."""
        s, d = self.settings, self.family.dim
        if s.inference == "grid":
            grid = grid_posterior(log_likelihood, self.family, resolution=s.grid_resolution, prior=self.reward_prior())
            diagnostics = {"grid_resolution": s.grid_resolution, "grid_points": int(grid.points.shape[0])}
            return grid.points, grid.probs, 1, diagnostics, {"grid_log_density": grid.log_density}
        prior = self.reward_prior().pyro()
        if s.inference == "chees":
            res = sample_chees(log_likelihood, prior, num_chains=s.sampler("num_chains"),
                               num_samples=s.sampler("num_samples"), warmup_steps=s.sampler("warmup_steps"),
                               target_accept=s.sampler("target_accept_prob"), dense_mass=s.full_mass, seed=seed,
                               show_progress=show_progress)
            return res.samples.reshape(-1, d), None, res.samples.shape[0], res.diagnostics, {}
        if s.inference == "smc":
            res = sample_smc(log_likelihood, prior, num_particles=s.sampler("num_samples"),
                             target_ess=s.smc_target_ess, kernel=s.smc_kernel, num_mcmc_steps=s.smc_mcmc_steps,
                             seed=seed, show_progress=show_progress)
            return res.samples.reshape(-1, d), None, 1, res.diagnostics, {}
        model = make_model(log_likelihood, prior)
        if s.inference == "svi":
            res = run_svi(model, guide=s.svi_guide, num_steps=s.svi_steps, lr=s.svi_lr,
                          num_particles=s.svi_particles, num_samples=s.sampler("num_samples"), seed=seed,
                          show_progress=show_progress)
            return res.samples.reshape(-1, d), None, 1, res.diagnostics, {}
        res = run_mcmc(model, kernel=s.inference, num_samples=s.sampler("num_samples"),
                       warmup_steps=s.sampler("warmup_steps"), num_chains=s.sampler("num_chains"),
                       target_accept_prob=s.sampler("target_accept_prob"), full_mass=s.full_mass,
                       init_strategy=s.init_strategy, step_size=s.hmc_step_size, num_steps=s.hmc_num_steps,
                       max_tree_depth=s.max_tree_depth, jit_compile=s.jit_compile, seed=seed,
                       show_progress=show_progress)
        return res.samples.reshape(-1, d), None, res.samples.shape[0], res.diagnostics, {}


def second_round_seeds(seed: int) -> tuple[int, int]:
    """Two seeds for ``rounds: 2``, unrelated to ``seed``'s stream (the training set's and the
    sampler's) and to the calibration's (:func:`kdbirl.likelihood.tempering.independent_seed`):
    the truncated prior draws', and the second round's rollouts'. NumPy's ``SeedSequence``
    hashes ``(seed, tag)``."""
    import numpy as np

    state = np.random.SeedSequence([check_int("seed", seed, minimum=0), 0x7472756E63]).generate_state(2, np.uint64)
    return int(state[0] >> 1), int(state[1] >> 1)


class KDBIRLMethod(Method):
    """KD-BIRL behind the harness's method interface (name ``kdbirl``).

    The training-set size comes from the problem (the config's ``demos``).
    """

    name = "kdbirl"
    Settings = KDBIRLSettings

    def _kdbirl(self, problem: Problem) -> KDBIRL:
        return KDBIRL(problem.model, problem.family, training_rewards=problem.training_rewards,
                      training_pairs=problem.training_pairs, horizon=problem.horizon, agent=problem.agent,
                      alpha=problem.alpha, settings=self.settings,
                      simulator=problem.simulator if problem.expert.observations is not None else None)

    def check(self, problem: Problem) -> None:
        self._kdbirl(problem).reward_prior()  # the constructor checks the settings against the family

    def prior(self, problem: Problem) -> RewardPrior:
        return self._kdbirl(problem).reward_prior()

    def fit(self, problem: Problem, *, seed: int = 0, show_progress: bool = True) -> Posterior:
        return self._kdbirl(problem).fit(problem.expert, seed=seed, show_progress=show_progress)
