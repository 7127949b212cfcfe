"""A tempered CKDE likelihood, ``L(R)^tau``, with ``tau`` calibrated by simulation.

Why (measured in ``docs/calibration.md``): the CKDE likelihood multiplies
``n`` smoothed densities ``p_hat(x_i | R)``, each estimated from the few
training pairs whose rewards are near ``R``. Its curvature is far larger than
the true likelihood's (a pair the nearest training agents never showed costs
the full state-kernel floor), so the posterior is too narrow: SBC ranks of
the paper's setting are U-shaped. It is a *general* (pseudo-)likelihood, and
general Bayesian updating (Bissiri, Holmes and Walker 2016) learns with
``p(theta) L(theta)^tau``; Syring and Martin (2019, "Calibrating general
posterior credible regions") choose ``tau`` so that the credible regions have
their nominal frequentist coverage, found by simulation.

Here the simulation is on the prior, which is exactly what SBC asks for:

1. draw ``J`` truths from the inference prior; for each, generate an expert
   data set as the expert is modelled (agent kind, horizon, ``n`` pairs from
   ``ceil(n / horizon)`` trajectories with uniform random starts);
2. evaluate the fitted CKDE on ``P`` design points drawn from the prior (a
   scrambled Sobol sequence mapped to the prior) and at each truth;
3. for each ``tau`` on a log grid, the tempered posterior is the design
   points weighted by ``exp(tau * log L)`` (self-normalised importance
   sampling from the prior), and the truth's credible level is
   ``u_j = P_post(density > density at the truth)`` (its highest-density
   level); a calibrated posterior gives ``u_j`` uniform on (0, 1);
4. keep the ``tau`` whose coverage curve ``q -> mean_j 1[u_j <= q]`` is
   closest to the diagonal (root-mean-square over ``q = 0.05, ..., 0.95``).

The training set is not regenerated, so the cost is ``J`` expert rollouts
(batched) plus one CKDE evaluation of ``P + J`` rewards on the union of the
simulated pairs, paid once per likelihood and expert-set size ``n``
(``KDBIRL.fit_likelihood``); nothing is specific to a family, a prior, an
inference method or ``n``. With the likelihood's training set given, its agents
serve as the first ``min(J, K)`` simulated experts, each scored leaving its own
pairs out (:func:`training_simulations`), and only the others are solved.

A truncated prior region (``region``, KD-BIRL's second round) calibrates the truncated
problem instead: truths and design points are the prior's draws inside it.

Size: about 550 lines, because the search, its statistics and the ways of
drawing the simulated experts (fresh, the training agents left out one at a
time, and inside a truncated region) belong to one procedure whose parts share
its seeding and protocol.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
import torch
from torch import Tensor

from kdbirl.validate import check_int, check_seed
from kdbirl.demos import (Agent, Demonstrations, TrainingSet, agent_policy, concat_demonstrations, encode_pairs,
                          rollout)
from kdbirl.mdp.model import TabularMDP
from kdbirl.likelihood.truncation import MAX_PROPOSALS, draws_inside
from kdbirl.priors import Prior, RewardPrior, as_reward_prior
from kdbirl.rewards import RewardFamily

TAU_GRID: tuple[float, ...] = tuple(float(t) for t in torch.logspace(-3, 1, 81, dtype=torch.float64))
"""Candidate tempering powers: 81 log-spaced values from 1e-3 to 10."""
CALIBRATION_LEVELS: tuple[float, ...] = tuple(round(0.05 * k, 2) for k in range(1, 20))
"""Credible levels whose coverage the search matches (0.05, ..., 0.95)."""


@dataclass(frozen=True)
class Tempering:
    """A calibrated tempering power and what the search measured."""

    tau: float
    """The likelihood's power (1 = the plain CKDE)."""
    expert_pairs: int
    """``n``: the expert-set size it was calibrated for."""
    simulations: int
    """``J``: simulated expert data sets."""
    design_points: int
    """``P``: prior draws the tempered posteriors were estimated on."""
    coverage_error: float
    """RMS gap between empirical and nominal coverage at ``tau``."""
    coverage_error_plain: float
    """The same at ``tau = 1`` (the untempered likelihood)."""
    coverage_90: float
    """Empirical coverage of the 90 % highest-density region at ``tau``."""
    coverage_90_plain: float
    min_design_ess: float
    """Smallest importance-sampling ESS of the design weights at ``tau`` over the simulations."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Tempering:
        try:
            return cls(**{k: data[k] for k in cls.__dataclass_fields__})
        except (KeyError, TypeError) as exc:
            raise ValueError(f"tempering: got {data!r}, expected the fields of Tempering ({exc})") from None


def credible_levels(tau: float, design_loglik: Tensor, truth_loglik: Tensor, design_logprior: Tensor | None = None,
                    truth_logprior: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Highest-density credible level of each truth under the tempered posterior.

    Args:
        tau: the likelihood's power.
        design_loglik: ``[J, P]`` ``log L_j`` at ``P`` prior draws, per data set ``j``.
        truth_loglik: ``[J]`` ``log L_j`` at data set ``j``'s truth.
        design_logprior, truth_logprior: ``[P]`` / ``[J]`` log prior densities
            (only their differences matter; ``None`` for a flat prior).

    Returns:
        ``(u [J], ess [J])``: the posterior mass of strictly higher density
        than the truth (plus half the mass of equal density), and the
        importance-sampling ESS of the design weights.
    """
    if design_logprior is None and truth_logprior is None:
        dens, dens_truth = design_loglik, truth_loglik  # a flat prior: the order does not depend on tau
    else:
        dens = tau * design_loglik + (0.0 if design_logprior is None else design_logprior)
        dens_truth = tau * truth_loglik + (0.0 if truth_logprior is None else truth_logprior)
    w = _weights(tau, design_loglik)
    total = w.sum(1)
    above = (w * (dens > dens_truth[:, None])).sum(1) / total
    equal = (w * (dens == dens_truth[:, None])).sum(1) / total
    ess = total.pow(2) / w.pow(2).sum(1)
    return above + 0.5 * equal, ess


def coverage_curve(levels_u: Tensor, levels: tuple[float, ...] = CALIBRATION_LEVELS) -> Tensor:
    """``[Q]`` share of truths inside the ``q`` highest-density region, for each ``q``."""
    q = torch.tensor(levels, dtype=torch.float64)
    return (levels_u[None, :] <= q[:, None]).double().mean(1)


def _weights(tau: float, design_loglik: Tensor) -> Tensor:
    """``[J, P]`` unnormalised tempered posterior weights of the design points."""
    # clamped: weights below e^-600 are zero to any sum here, and denormal floats are slow
    return torch.exp((tau * (design_loglik - design_loglik.max(1, keepdim=True).values)).clamp_(min=-600.0))


def marginal_levels(weights: Tensor, below: Tensor, equal: Tensor) -> Tensor:
    """``[d, J]`` posterior CDF of each coordinate at the truth, ``P(theta_k < theta*_k) + P(=) / 2``.

    Args:
        weights: ``[J, P]`` design weights (unnormalised).
        below, equal: ``[d, J, P]`` design coordinate below / equal to the truth's.
    """
    total = weights.sum(1)
    return ((weights * below).sum(2) + 0.5 * (weights * equal).sum(2)) / total


def choose_tau(design_loglik: Tensor, truth_loglik: Tensor, *, design_logprior: Tensor | None = None,
               truth_logprior: Tensor | None = None, design: Tensor | None = None, truths: Tensor | None = None,
               taus: tuple[float, ...] = TAU_GRID, levels: tuple[float, ...] = CALIBRATION_LEVELS,
               standardized: bool = True) -> tuple[float, Tensor]:
    """The ``tau`` of ``taus`` whose credible regions have the most nearly nominal coverage.

    The statistics: the truth's highest-density level (:func:`credible_levels`,
    coverage of HPD regions) and, when ``design [P, d]`` and ``truths [J, d]``
    are given, each coordinate's posterior CDF at the truth (coverage of its
    central intervals). The error of a candidate is the mean over the
    statistics of the RMS gap between empirical and nominal coverage at
    ``levels``. It is evaluated on every 4th candidate first, then on all
    candidates within 4 steps of the best of those (the error is smooth in
    ``log tau``; this saves three quarters of the work).

    Returns:
        ``(tau, errors [T])``, the error of every evaluated candidate
        (``inf`` where skipped); ties go to the candidate nearest 1 (least tempering).
    """
    return search_tau(design_loglik, truth_loglik, design_logprior, truth_logprior, design, truths, taus, levels,
                   standardized)[:2]


def search_tau(design_loglik: Tensor, truth_loglik: Tensor, design_logprior: Tensor | None,
            truth_logprior: Tensor | None, design: Tensor | None, truths: Tensor | None,
            taus: tuple[float, ...], levels: tuple[float, ...],
            standardized: bool) -> tuple[float, Tensor, FlatPriorLevels | None]:
    """:func:`choose_tau`, and its flat-prior levels (``None`` under another prior) for the caller to reuse."""
    q = torch.tensor(levels, dtype=torch.float64)
    weight = 1.0 / (q * (1 - q)) if standardized else torch.ones_like(q)
    weight = weight / weight.sum()
    err = torch.full((len(taus),), math.inf, dtype=torch.float64)
    if design is not None and truths is not None:
        below = (design.T[:, None, :] < truths.T[:, :, None]).to(torch.float64)  # [d, J, P]
        equal = (design.T[:, None, :] == truths.T[:, :, None]).to(torch.float64)
    else:
        below = equal = None

    flat = FlatPriorLevels(design_loglik, truth_loglik) if design_logprior is None and truth_logprior is None else None

    def levels_at(tau: float) -> Tensor:
        if flat is not None:
            return flat(tau)[0]
        return credible_levels(tau, design_loglik, truth_loglik, design_logprior, truth_logprior)[0]

    def evaluate(indices: list[int]) -> None:
        for i in indices:
            if math.isinf(float(err[i])):
                u = levels_at(taus[i])
                errors = [((coverage_curve(u, levels) - q).pow(2) * weight).sum().sqrt()]
                if below is not None:
                    pit = marginal_levels(_weights(taus[i], design_loglik), below, equal)  # [d, J]
                    central = ((pit - 0.5).abs()[:, None, :] < q[None, :, None] / 2).double().mean(2)  # [d, Q]
                    errors.extend(((central - q).pow(2) * weight).sum(1).sqrt())
                err[i] = torch.stack(errors).mean()

    coarse = sorted(set(range(0, len(taus), 4)) | {len(taus) - 1})
    evaluate(coarse)
    best = int(err.argmin())
    evaluate(list(range(max(0, best - 4), min(len(taus), best + 5))))
    near = torch.nonzero(err <= err.min() + 1e-12).reshape(-1)
    logs = torch.tensor([abs(math.log(taus[i])) for i in near.tolist()])
    return float(taus[int(near[int(logs.argmin())])]), err, flat


class FlatPriorLevels:
    """:func:`credible_levels` under a flat prior, for many ``tau``: ``levels(tau) -> (u [J], ess [J])``.

    With a flat prior the density order is the likelihood's whatever ``tau``, so which design
    points lie above and level with each truth is fixed: the ``[J, P]`` log likelihoods (computed
    once by the caller) and the masks are built once, and each ``tau`` is only a reweighting. Per
    ``tau`` this costs one scaled ``exp`` of the centred log likelihoods into a reused buffer, its
    row sums and its dot product with the mask above (and with the mask level only where some truth
    is level with a design point), over blocks of rows small enough to stay in cache; the clamp of
    :func:`_weights` is applied only where some weight falls below it. Measured in
    ``docs/calibration.md`` (the search's cost): 3.1x faster than the earlier full-matrix masked
    sums on the Figure 1 problem (where the search was about 70 % of a fit), 1.5x at l = 64, with
    the same tau; equal to :func:`credible_levels` to rounding. (One batched ``bmm`` of the weights
    with stacked masks was slower: it cost about as much as the ``exp`` itself.) Calibration was
    95 % of KD-BIRL's time in the size sweep, and these searches most of it
    (``docs/bench_inference.md``).
    """

    BLOCK_ELEMENTS = 1 << 16
    """Weights per block of rows (512 KiB of float64)."""

    def __init__(self, design_loglik: Tensor, truth_loglik: Tensor) -> None:
        self.centered = (design_loglik - design_loglik.max(1, keepdim=True).values).contiguous()  # [J, P], as _weights
        truth = truth_loglik[:, None]
        self.above = (design_loglik > truth).to(design_loglik.dtype).contiguous()  # [J, P] masks
        equal = design_loglik == truth
        self.has_equal = bool(equal.any())
        self.equal = equal.to(design_loglik.dtype).contiguous() if self.has_equal else None
        self.lowest = float(self.centered.min()) if self.centered.numel() else 0.0
        J, P = self.centered.shape
        self.rows = max(1, min(J, self.BLOCK_ELEMENTS // max(P, 1)))
        self.buffer = torch.empty(self.rows, P, dtype=self.centered.dtype)

    def __call__(self, tau: float, with_ess: bool = False) -> tuple[Tensor, Tensor | None]:
        J, dtype = self.centered.shape[0], self.centered.dtype
        total, above = torch.empty(J, dtype=dtype), torch.empty(J, dtype=dtype)
        equal = torch.empty(J, dtype=dtype) if self.has_equal else None
        squares = torch.empty(J, dtype=dtype) if with_ess else None
        clamp = tau * self.lowest < -600.0
        for r0 in range(0, J, self.rows):
            r1 = min(J, r0 + self.rows)
            w = torch.mul(self.centered[r0:r1], tau, out=self.buffer[:r1 - r0])
            if clamp:  # as _weights: below e^-600 a weight is zero to any sum here, and denormals are slow
                w.clamp_(min=-600.0)
            w.exp_()
            torch.sum(w, 1, out=total[r0:r1])
            torch.linalg.vecdot(w, self.above[r0:r1], out=above[r0:r1])
            if equal is not None:
                torch.linalg.vecdot(w, self.equal[r0:r1], out=equal[r0:r1])
            if squares is not None:
                torch.linalg.vecdot(w, w, out=squares[r0:r1])
        u = above / total
        if equal is not None:
            u = u + 0.5 * (equal / total)
        ess = total.pow(2) / squares if squares is not None else None
        return u, ess


def prior_design(family: RewardFamily, n: int, *, prior: Prior | RewardPrior = "uniform", prior_scale: float = 1.0,
                 seed: int = 0) -> Tensor:
    """``[n, d]`` scrambled-Sobol draws from the inference prior (box or Gaussian; the
    shared :class:`~kdbirl.priors.RewardPrior`'s quantile map)."""
    engine = torch.quasirandom.SobolEngine(family.dim, scramble=True, seed=check_seed("seed", seed))
    u = engine.draw(check_int("n", n, minimum=1), dtype=torch.float64).clamp(1e-12, 1 - 1e-12)
    return as_reward_prior(family, prior, prior_scale).quantile(u)


def simulate_experts(model: TabularMDP, rewards: Tensor, n_pairs: int, *, horizon: int, agent: Agent,
                     alpha: float, generator: torch.Generator,
                     trajectory_lengths: tuple[int, ...] | None = None) -> tuple[Demonstrations, Tensor]:
    """``n_pairs`` expert pairs for each of ``rewards [J, S]``, all at once.

    Same protocol as :func:`kdbirl.demos.expert_demonstrations` (the first
    ``n`` pairs of ``ceil(n / horizon)`` trajectories from the start
    distribution), batched over rewards. ``trajectory_lengths``: instead, the
    real data's structure, one trajectory of each length (summing to ``n``), each
    from the start distribution (:func:`trajectory_structure`).

    Returns:
        ``(pairs, owner [J * n])``: the pairs grouped by reward, and the reward of each
        (``pairs.trajectory_ids`` tell each simulated set's trajectories apart).
    """
    n = check_int("n_pairs", n_pairs, minimum=1)
    J = rewards.shape[0]
    if trajectory_lengths is not None:
        lengths = torch.as_tensor(trajectory_lengths, dtype=torch.long)
        if lengths.ndim != 1 or lengths.numel() == 0 or bool((lengths < 1).any()) or int(lengths.sum()) != n:
            raise ValueError(f"trajectory_lengths: got {list(trajectory_lengths)}, expected positive lengths "
                             f"summing to n_pairs = {n}")
        T, N = int(lengths.max()), lengths.shape[0]
        trajs, _ = rollout(model, agent_policy(model, rewards, agent, alpha), N, T, seed=generator)
        step = torch.arange(J * N * T)
        keep = (step % T) < lengths.repeat(J).repeat_interleave(T)
        return trajs.to_pairs().subset(keep), torch.arange(J).repeat_interleave(n)
    n_traj = math.ceil(n / horizon)
    trajs, _ = rollout(model, agent_policy(model, rewards, agent, alpha), n_traj, horizon, seed=generator)
    pairs = trajs.to_pairs()
    per = n_traj * horizon
    keep = (torch.arange(J * per) % per) < n
    return pairs.subset(keep), torch.arange(J).repeat_interleave(n)


def trajectory_structure(pairs: Demonstrations, horizon: int) -> tuple[int, ...] | None:
    """The lengths of ``pairs``' trajectories (in order of first appearance), or ``None`` where they are
    the default protocol's (``ceil(n / horizon)`` trajectories of ``horizon`` pairs, the last cut to fit),
    which :func:`simulate_experts` then follows unchanged."""
    ids = pairs.trajectory_ids
    _, counts = torch.unique_consecutive(ids, return_counts=True)
    if int(torch.unique(ids).numel()) != counts.numel():  # a trajectory's pairs not contiguous: count them anyway
        _, counts = torch.unique(ids, return_counts=True)
    lengths = tuple(int(c) for c in counts)
    n = len(pairs)
    full, rest = divmod(n, horizon)
    default = (horizon,) * full + ((rest,) if rest else ())
    return None if lengths == default else lengths


def independent_seed(seed: int) -> int:
    """A seed for the calibration's own draws, unrelated to ``seed``'s stream.

    :class:`~kdbirl.pipeline.KDBIRL` gives the training set and the calibration the same seed, and
    both draw rewards with ``family.sample_prior`` first: from a generator seeded with ``seed`` the
    calibration's first ``K`` truths would be the training rewards themselves, scored by a CKDE
    holding their own agents' pairs (which is what ``calibration_truths: prior`` does, kept for its
    ``tau``; ``docs/calibration.md``). NumPy's ``SeedSequence`` hashes ``(seed, tag)`` into an
    unrelated seed.
    """
    return int(np.random.SeedSequence([check_seed("seed", seed), 0x6B646269]).generate_state(1, np.uint64)[0] >> 1)


def training_simulations(likelihood, training: TrainingSet, count: int,
                         n: int) -> tuple[Tensor, Demonstrations, Tensor, Tensor] | None:
    """The first ``count`` training agents as simulated experts, or ``None``.

    Returns ``(truths [count, d], pairs, owner, columns [count])``: agent ``k``'s reward, the
    ``count * n`` pairs grouped by agent, the agent of each, and the likelihood's column
    (``training_rewards`` row) of each agent, which its set leaves out.

    Agent ``k``'s set is its first ``n`` training pairs. The training set draws its rewards from the
    family's prior and rolls each agent out from the start distribution in trajectories of the
    training horizon, kept in trajectory order (:func:`kdbirl.demos.training_set`): the first ``n``
    pairs are the first ``n`` of ``ceil(n / horizon)`` such trajectories, as :func:`simulate_experts`
    draws a set. With agent ``k``'s pairs left out of the CKDE, its reward and this set are an
    independent prior draw and its data, as a fresh simulation's are, facing the other ``K - 1`` agents.

    ``None`` (simulate afresh instead) when the set does not fit: ``likelihood`` was not fitted on it
    (other training rewards), an agent has fewer than ``n`` pairs, or the pairs
    are not grouped by agent. (The training set trims only the last pair of some agents' blocks,
    which an agent with at least ``n`` pairs left does not need.) The caller checks that the
    prior is the family's box and the expert structure the default one; the agent model, horizon and
    encoding must be the training set's (as :class:`~kdbirl.pipeline.KDBIRL` calls it).
    """
    K = training.reward_params.shape[0]
    if count < 1 or likelihood.num_training_rewards != K:
        return None
    params = training.reward_params.detach().cpu().double()
    # the likelihood keeps its training rewards sorted (merge_training_pairs): agent k is column columns[k]
    unique, columns = torch.unique(params, dim=0, return_inverse=True)
    if unique.shape[0] != K or not torch.equal(likelihood.training_rewards.detach().cpu().double()[columns], params):
        return None  # another training set, or two agents with one reward (one column)
    index = training.reward_index
    per_agent = torch.bincount(index, minlength=K)
    if bool((per_agent[:count] < n).any()) or not bool((index[1:] >= index[:-1]).all()):
        return None
    first = torch.cumsum(per_agent, 0) - per_agent  # each agent's block is contiguous, in trajectory order
    rank = torch.arange(index.shape[0]) - first[index]
    keep = (index < count) & (rank < n)
    order = torch.argsort(index[keep] * n + rank[keep])
    chosen = torch.nonzero(keep).reshape(-1)[order]
    return params[:count], training.pairs.subset(chosen), index[chosen], columns[:count]


@torch.no_grad()
def calibrate_tempering(likelihood, model: TabularMDP, family: RewardFamily, *, expert_pairs: int, horizon: int,
                        encoding: str = "coords_move", agent: Agent = "optimal", alpha: float = 1.0,
                        prior: Prior | RewardPrior = "uniform", prior_scale: float = 1.0,
                        prior_centre: Any = None, simulations: int = 200,
                        design_points: int = 4096, seed: int = 0, block: int = 1024,
                        marginals: bool = False, standardized: bool = True,
                        trajectory_lengths: tuple[int, ...] | None = None, repeats: str = "count",
                        training: TrainingSet | None = None, training_agents: int | None = None,
                        region: Callable[[Tensor], Tensor] | None = None) -> Tempering:
    """Choose the power ``tau`` of a fitted CKDE likelihood by simulation on the prior.

    Args:
        likelihood: a fitted :class:`~kdbirl.likelihood.CKDELikelihood`
            (its expert cache is replaced; set the real expert afterwards).
        model, family: the environment and the reward family.
        expert_pairs: ``n``, the size of the expert set to calibrate for.
        horizon, agent, alpha: the expert model (as the training agents').
        encoding: the likelihood's pair encoding.
        prior, prior_scale, prior_centre: the inference prior (truths and design points come from it),
            or ``prior`` the :class:`~kdbirl.priors.RewardPrior` itself.
        simulations: ``J`` simulated expert data sets.
        design_points: ``P`` prior draws for the tempered posteriors.
        seed: seeds the truths, the rollouts and the design.
        block: rewards per likelihood evaluation.
        marginals: calibrate each parameter's central intervals too, not only
            the highest-density regions (:func:`choose_tau`).
        trajectory_lengths: the real data's trajectory lengths (:func:`trajectory_structure`);
            ``None``: ``ceil(n / horizon)`` trajectories of ``horizon`` pairs.
        repeats: ``count`` (every pair counts) or ``once`` (each trajectory's distinct pairs
            count once, as the likelihood then scores the real expert's).
        training: the likelihood's training set, or ``None``. Given, and where it can serve
            (:func:`training_simulations`), its agents are the first ``min(J, K)`` simulated
            experts: truth the agent's reward, data its first ``n`` training pairs, each scored
            by the CKDE without that agent (``set_expert(leave_out=...)``); only the other
            ``J - K`` are drawn and solved here. A truth then faces ``K - 1`` training agents
            instead of ``K``. Given at all, the fresh truths (all ``J`` where the training set
            cannot serve) come from :func:`independent_seed`'s stream, not ``seed``'s.
        training_agents: how many of the training set's first agents may serve as simulated
            experts (those whose rewards are prior draws; KD-BIRL's second round adds agents drawn
            from a truncated prior, which must not be truths); ``None``: all ``K``.
        region: a membership test ``theta [B, d] -> bool [B]``, or ``None``. Given, the
            calibration is the truncated problem's: truths and design points are prior draws inside
            the region (rejection; the design's scrambled-Sobol points kept where inside, from a
            sequence long enough to keep ``P``), and no training agent serves as a truth.

    Returns:
        :class:`Tempering`.
    """
    n = check_int("expert_pairs", expert_pairs, minimum=1)
    J = check_int("simulations", simulations, minimum=10)
    P = check_int("design_points", design_points, minimum=16)
    gen = torch.Generator().manual_seed(check_seed("seed", seed))
    reward_prior = as_reward_prior(family, prior, prior_scale, prior_centre)
    if repeats not in ("count", "once"):
        raise ValueError(f"repeats: got {repeats!r}, expected 'count' or 'once'")
    if training is not None and not isinstance(training, TrainingSet):
        raise ValueError(f"training: got a {type(training).__name__}, expected a kdbirl.demos.TrainingSet or None")
    trained = None
    if training is not None and reward_prior.kind == "uniform" and trajectory_lengths is None and region is None:
        agents = training.reward_params.shape[0] if training_agents is None else \
            min(check_int("training_agents", training_agents, minimum=0), training.reward_params.shape[0])
        trained = training_simulations(likelihood, training, min(J, agents), n)
    J_t = 0 if trained is None else trained[0].shape[0]
    if training is not None:  # fresh truths from a stream of their own: `seed`'s is the training set's when both
        gen = torch.Generator().manual_seed(independent_seed(seed))  # get the fit's seed (independent_seed)
    def draw(count: int) -> Tensor:
        if reward_prior.kind == "uniform":  # the family's draws: no truth where its reward distance is undefined
            return family.sample_prior(count, generator=gen)
        return reward_prior.sample(count, generator=gen)

    share = 1.0
    if region is None:
        truths = draw(J - J_t)
    else:  # the truncated prior: prior draws inside the region, in proposal order
        truths, accepted, proposed = draws_inside(region, draw, J - J_t)
        if truths is None:
            raise ValueError(f"region: got a region holding under {J / MAX_PROPOSALS:.1e} of the prior, expected one "
                             f"that {J} prior draws can fill")
        share = max(accepted / proposed, 1e-6)
    if J_t < J:
        pairs, owner = simulate_experts(model, family.rewards(truths), n, horizon=horizon, agent=agent, alpha=alpha,
                                        generator=gen, trajectory_lengths=trajectory_lengths)
    design_seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
    if region is None:
        design = prior_design(family, P, prior=reward_prior, seed=design_seed)
    else:  # a Sobol sequence about 2 / share times as long, its points inside the region, the first P kept
        size = 2 ** math.ceil(math.log2(max(P, 2.0 * P / share)))
        design = prior_design(family, min(size, 2**22), prior=reward_prior, seed=design_seed)
        design = design[region(design)][:P]
        if design.shape[0] < 16:
            raise ValueError(f"region: got {design.shape[0]} design points inside it, expected at least 16")
        P = design.shape[0]
    if trained is None:
        leave = None
    else:  # the training agents first (sets 0..J_t-1, each leaving its own agent out), then the fresh ones
        t_truths, t_pairs, t_owner, t_columns = trained
        if J_t < J:
            offset = int(t_pairs.trajectory_ids.max()) + 1  # the fresh trajectories' ids after the training ones'
            pairs = concat_demonstrations([t_pairs, Demonstrations(
                pairs.states, pairs.actions, pairs.next_states, pairs.next_actions, pairs.trajectory_ids + offset)])
            owner, truths = torch.cat([t_owner, owner + J_t]), torch.cat([t_truths, truths])
        else:
            pairs, owner, truths = t_pairs, t_owner, t_truths
        leave = torch.where(owner < J_t, t_columns[owner.clamp(max=J_t - 1)], -1)
    inputs = encode_pairs(model, pairs.states, pairs.actions, encoding)
    if leave is None:
        unique, inverse = torch.unique(inputs, dim=0, return_inverse=True)
        unique_leave = None
    else:  # rows are (pair, agent left out): the same pair from two training agents scores two CKDEs
        keyed, inverse = torch.unique(torch.cat([inputs, leave[:, None].to(inputs.dtype)], 1), dim=0,
                                      return_inverse=True)
        unique, unique_leave = keyed[:, :-1], keyed[:, -1].long()
    counts = torch.zeros(unique.shape[0], J, dtype=torch.float64).index_put_((inverse, owner),
                                                                             torch.ones((), dtype=torch.float64), accumulate=True)
    if repeats == "once":  # each (pair, trajectory) once: count the distinct trajectories holding the pair
        combos = torch.unique(torch.stack([inverse, pairs.trajectory_ids, owner], 1), dim=0)
        counts = torch.zeros_like(counts).index_put_((combos[:, 0], combos[:, 2]),
                                                     torch.ones((), dtype=torch.float64), accumulate=True)
    if unique_leave is None:  # each distinct row once; counts [rows, J] sum the sets
        likelihood.set_expert(unique)  # (any likelihood with the CKDE's interface, e.g. sbi's cell likelihood)
    else:
        likelihood.set_expert(unique, leave_out=unique_leave)
    # each set holds at most n of the n_u distinct rows, so its sum is not a dense [B, n_u] x [n_u, J] product
    # (30x the work at l = 64, where n_u = 3900 and J = 200) but SciPy's dense x CSR product with the counts
    # (measured at l = 64: 0.03 s a block of 1024 rewards, against 0.16 s dense and 0.12 s for torch's
    # gather of each set's columns)
    weights = sp.csr_matrix(counts.T.numpy())  # [J, rows]

    def set_sums(L: Tensor) -> Tensor:  # [b, rows] per-row log densities -> [b, J]
        return torch.from_numpy(np.asarray(L.numpy() @ weights.T))

    folded = getattr(likelihood, "set_log_likelihoods", None)  # the CKDE's: no [B, n] per-pair scores

    def per_set(theta: Tensor) -> Tensor:  # [B, d] -> [B, J]: log L of every simulated set
        if folded is not None:
            return torch.cat([folded(theta[i:i + block], weights).to(torch.float64)
                              for i in range(0, theta.shape[0], block)])
        return torch.cat([set_sums(likelihood.per_pair(None, theta[i:i + block]).to(torch.float64))
                          for i in range(0, theta.shape[0], block)])

    design_ll = per_set(design).T.contiguous()  # [J, P]
    truth_ll = per_set(truths).diagonal().clone()  # [J]: each set at its own truth
    if reward_prior.kind == "uniform":
        lp_design = lp_truth = None
    else:
        lp_design, lp_truth = reward_prior.log_prob(design), reward_prior.log_prob(truths)
    tau, errors, flat = search_tau(design_ll, truth_ll, lp_design, lp_truth, design if marginals else None,
                                truths if marginals else None, TAU_GRID, CALIBRATION_LEVELS, standardized)
    if flat is not None:  # the search's precomputed masks: two more reweightings
        (u_tau, ess), (u_one, _) = flat(tau, with_ess=True), flat(1.0)
    else:
        u_tau, ess = credible_levels(tau, design_ll, truth_ll, lp_design, lp_truth)
        u_one, _ = credible_levels(1.0, design_ll, truth_ll, lp_design, lp_truth)
    nominal = torch.tensor(CALIBRATION_LEVELS, dtype=torch.float64)
    plain_error = float((coverage_curve(u_one) - nominal).pow(2).mean().sqrt())
    return Tempering(
        tau=tau, expert_pairs=n, simulations=J, design_points=P,
        coverage_error=float(errors.min()), coverage_error_plain=plain_error,
        coverage_90=float((u_tau <= 0.9).double().mean()), coverage_90_plain=float((u_one <= 0.9).double().mean()),
        min_design_ess=float(ess.min()),
    )


__all__ = [
    "CALIBRATION_LEVELS", "FlatPriorLevels", "TAU_GRID", "Tempering", "calibrate_tempering", "choose_tau", "coverage_curve",
    "credible_levels", "independent_seed", "prior_design", "search_tau", "simulate_experts", "training_simulations", "trajectory_structure",
]
