"""The exact posterior under the expert model, for tabular problems.

The expert's pairs come from a Markov policy ``pi_theta`` (the optimal agent
greedy in ``Q`` with ties broken uniformly, or the Boltzmann agent), and the
start and transition probabilities do not depend on the reward, so the exact
likelihood of the pairs is ``prod_i pi_theta(a_i | s_i)``:

- Boltzmann experts: ``pi = softmax(alpha Q)``, BIRL's likelihood;
- optimal experts: ``1 / |A*(s_i)|`` when every expert action is optimal and
  0 otherwise, so the posterior is the prior restricted to the rewards under
  which the expert is optimal (weighted by the tie factor, which only matters
  on the measure-zero set of exact ties).

For ``d <= 3`` it is evaluated on the same parameter grid as KD-BIRL's grid
posterior by one batched value iteration over all grid rewards
(:func:`kdbirl.demos.agent_policy`, the very agent that generated the data,
:func:`reference_posterior`). Beyond that a grid is out of reach (``101^4``
solves), and :func:`sampled_reference_posterior` draws from the same posterior
by a population of random-walk Metropolis chains, each step one batched solve
of the chains' proposals. Any method's posterior is compared to it by
Wasserstein-1 (:func:`reference_distance`).
"""
from __future__ import annotations

import math
import time
import warnings
from collections import deque
from typing import Any

import torch
from torch import Tensor

from kdbirl.demos import Agent, Demonstrations, agent_policy
from kdbirl.diagnostics import chain_diagnostics
from kdbirl.mdp.model import TabularMDP
from kdbirl.inference import grid_posterior
from kdbirl.metrics import wasserstein1
from kdbirl.metrics.policy import normalized_evd
from kdbirl.posterior import Posterior
from kdbirl.rewards import RewardFamily
from kdbirl.validate import check_int

R_HAT_WARN = 1.1
"""Above this R-hat (or where it is undefined) the harness warns that its sampled reference has not mixed."""

TARGET_ACCEPTANCE = 0.234
"""The random-walk Metropolis acceptance rate the warm-up adapts the step towards
(Roberts, Gelman and Gilks 1997)."""


def expert_log_likelihood(model: TabularMDP, family: RewardFamily, expert: Demonstrations, theta: Tensor, *,
                          agent: Agent = "optimal", alpha: float = 1.0, block: int = 4096) -> Tensor:
    """``[B]`` exact ``sum_i log pi_theta(a_i | s_i)`` of the expert pairs for parameters ``theta [B, d]``.

    ``-inf`` where an optimal agent could not have taken some expert action.
    """
    expert.validate_for(model.n_states, model.n_actions)
    counts = torch.zeros(model.n_states, model.n_actions, dtype=torch.float64)
    counts.index_put_((expert.states, expert.actions), torch.ones((), dtype=torch.float64), accumulate=True)
    seen = counts > 0
    out = []
    for i in range(0, theta.shape[0], block):
        pi = agent_policy(model, family.rewards(theta[i:i + block]), agent, alpha)  # [b, S, A]
        log_pi = torch.where(seen, torch.log(pi), torch.zeros((), dtype=torch.float64))
        out.append((log_pi * counts).sum((1, 2)))
    return torch.cat(out)


def reference_posterior(model: TabularMDP, family: RewardFamily, expert: Demonstrations, *,
                        agent: Agent = "optimal", alpha: float = 1.0, resolution: int = 101) -> Posterior:
    """The exact posterior of the expert model on the prior box's grid (``d <= 3``).

    Returns:
        A weighted :class:`~kdbirl.posterior.Posterior` (method ``reference``)
        over the ``resolution ** d`` grid points.

    Raises:
        ValueError: no grid point explains the data (refine ``resolution``).
    """
    grid = grid_posterior(lambda th: expert_log_likelihood(model, family, expert, th, agent=agent, alpha=alpha),
                          family, resolution=resolution)
    if not torch.isfinite(grid.log_density).any():
        raise ValueError(f"resolution: got {resolution}, but no grid point makes every expert action optimal; "
                         "expected a finer grid")
    return Posterior("reference", family.rewards(grid.points), param_samples=grid.points, weights=grid.probs,
                     diagnostics={"grid_resolution": resolution,
                                  "support_points": int(torch.isfinite(grid.log_density).sum())})


def sampled_reference_posterior(model: TabularMDP, family: RewardFamily, expert: Demonstrations, *,
                                agent: Agent = "optimal", alpha: float = 1.0, initial: Tensor | None = None,
                                chains: int = 64, warmup: int = 200, draws: int = 200, seed: int = 0,
                                show_progress: bool = False) -> Posterior:
    """The exact posterior of the expert model, any ``d``, by random-walk Metropolis chains.

    The target is the prior box times :func:`expert_log_likelihood`; for an optimal expert that is
    the uniform distribution on the rewards under which every expert action is optimal. The chains
    start at the points among ``4 * chains`` prior draws (and ``initial``, e.g. the truth's
    parameters, which always explain a simulated optimal expert) that explain the data, drawn in
    proportion to their likelihood. Each step proposes ``theta + s L z`` for every chain at once and
    solves the proposals inside the box in one batch; during ``warmup`` steps ``L`` follows the chains'
    pooled covariance (Haario et al. 2001's adaptive Metropolis, recomputed every 25 steps) and ``s``
    is tuned towards :data:`TARGET_ACCEPTANCE` by a decreasing Robbins-Monro step. The draws after
    it are kept. Written here because no library samples a target whose every evaluation is one
    batched MDP solve of all chains; its diagnostics are the project's
    (:func:`kdbirl.diagnostics.chain_diagnostics`: R-hat, bulk and tail ESS).

    Returns:
        A :class:`~kdbirl.posterior.Posterior` (method ``reference``) of ``chains * draws`` equally
        weighted draws laid out chain-major, its diagnostics the chains' plus ``sampler`` and ``solves``.

    Raises:
        ValueError: a bad count, an ``initial`` of the wrong shape or that does not explain the
            data, or no starting point explains the data (pass ``initial``).
    """
    chains = check_int("chains", chains, minimum=2)
    warmup = check_int("warmup", warmup, minimum=1)
    draws = check_int("draws", draws, minimum=4)
    d = family.dim

    def log_likelihood(theta: Tensor) -> Tensor:
        return expert_log_likelihood(model, family, expert, theta, agent=agent, alpha=alpha)

    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    pool = family.sample_prior(4 * chains, generator=gen)
    n_init = 0
    if initial is not None:
        init = torch.as_tensor(initial, dtype=torch.float64)
        if init.ndim not in (1, 2) or init.shape[-1] != d or not bool(torch.isfinite(init).all()) \
                or not bool(family.in_support(init.reshape(-1, d)).all()):
            raise ValueError(f"initial: got shape {tuple(init.shape)}, expected [{d}] or [k, {d}] finite points "
                             "inside the prior box")
        n_init = init.reshape(-1, d).shape[0]
        pool = torch.cat([init.reshape(-1, d), pool])
    ll_pool = log_likelihood(pool)
    solves = pool.shape[0]
    if n_init and not torch.isfinite(ll_pool[:n_init]).all():
        raise ValueError("initial: got a point that does not explain the expert's pairs (likelihood 0), "
                         "expected points with a finite log likelihood")
    if not torch.isfinite(ll_pool).any():
        raise ValueError(f"initial: got None, and none of {pool.shape[0]} prior draws explains the expert's pairs; "
                         "expected starting points (the truth's parameters, say)")
    pick = torch.multinomial(torch.softmax(ll_pool, 0), chains, replacement=True, generator=gen)
    theta, ll = pool[pick].clone(), ll_pool[pick].clone()
    width = family.high - family.low
    chol = torch.diag(0.05 * width)
    log_scale = 0.0
    kept, accepted, window = [], 0.0, deque(maxlen=100)  # the last 100 warm-up steps' positions
    from tqdm.auto import tqdm

    for step in tqdm(range(warmup + draws), desc="reference (RWM)", disable=not show_progress):
        z = torch.randn(chains, d, dtype=torch.float64, generator=gen)
        proposal = theta + math.exp(log_scale) * z @ chol.T
        inside = family.in_support(proposal)
        ll_new = torch.full((chains,), -math.inf, dtype=torch.float64)
        if inside.any():
            ll_new[inside] = log_likelihood(proposal[inside])
            solves += int(inside.sum())
        log_u = torch.log(torch.rand(chains, dtype=torch.float64, generator=gen))
        accept = torch.isfinite(ll_new) & (log_u < ll_new - ll)
        theta = torch.where(accept[:, None], proposal, theta)
        ll = torch.where(accept, ll_new, ll)
        rate = float(accept.double().mean())
        if step < warmup:
            log_scale += (rate - TARGET_ACCEPTANCE) / (1.0 + step) ** 0.6
            window.append(theta)
            if (step + 1) % 25 == 0:  # their pooled covariance
                x = torch.cat(list(window))
                cov = torch.cov(x.T).reshape(d, d) + torch.diag((1e-6 * width) ** 2)
                chol = 2.38 / math.sqrt(d) * torch.linalg.cholesky(cov)
        else:
            kept.append(theta)
            accepted += rate
    samples = torch.stack(kept, 1)  # [C, draws, d]
    seconds = time.perf_counter() - t0
    diagnostics = chain_diagnostics(samples, seconds=seconds, accept_prob=accepted / draws)
    diagnostics.update(sampler="rwm", solves=solves, warmup=warmup)
    flat = samples.reshape(-1, d)
    rewards = {"reward_basis": family.basis} if family.basis is not None else {"reward_samples": family.rewards(flat)}
    return Posterior("reference", param_samples=flat, num_chains=chains, diagnostics=diagnostics, **rewards)


def reference_distance(posterior: Posterior, reference: Posterior) -> dict[str, float]:
    """Wasserstein-1 of ``posterior`` to ``reference``: ``rewards`` (mean over
    states of the marginal W1) and, when both have parameters, ``params``."""
    out = {"rewards": wasserstein1(posterior.reward_samples, reference.reward_samples, posterior.weights,
                                   reference.weights)}
    if posterior.param_samples is not None and reference.param_samples is not None:
        out["params"] = wasserstein1(posterior.param_samples, reference.param_samples, posterior.weights,
                                     reference.weights)
    return out


def attach_exact_reference(cfg: Any, inputs: Any, posteriors: dict[str, Posterior],
                           entry: dict[str, Any], *, seed: int = 0) -> dict[str, Any]:
    """The harness's ``metrics.reference: exact`` (``entry`` unchanged otherwise): the exact posterior of
    ``cfg``'s expert model for the run's expert data (a grid up to 3 parameters, else
    :func:`sampled_reference_posterior` started at the truth), recorded as ``entry["reference"]`` (its
    ``nevd`` against the true reward, mean parameters, the grid's support points or the chains'
    diagnostics, seconds), and each method's
    ``w1_exact_rewards``, ``w1_exact_params`` and ``nevd_minus_exact`` (its ``nevd`` less the exact
    posterior's) added to ``entry["methods"][key]["metrics"]``.

    Raises:
        ValueError: demonstrations not simulated by the expert model, or (more than 3 parameters) a truth
            outside the prior box with no prior draw that explains the data.
    """
    if cfg.metrics.reference != "exact":
        return entry
    model, family, expert, reward = inputs.model, inputs.family, inputs.expert, inputs.reward
    if cfg.demos.logged or cfg.demos.expert is not None:
        raise ValueError("metrics.reference: got 'exact', expected it only for experts simulated by the "
                         "demos.agent (these demonstrations are logged or a shipped policy's)")
    t0 = time.perf_counter()
    m = cfg.metrics
    if family.dim <= 3:
        ref = reference_posterior(model, family, expert, agent=cfg.demos.agent, alpha=cfg.demos.alpha,
                                  resolution=m.reference_resolution)
        record = {"method": "exact", "sampler": "grid", "grid_resolution": m.reference_resolution,
                  "support_points": ref.diagnostics["support_points"]}
    else:
        start = _start(family, inputs.true_params)
        try:
            ref = sampled_reference_posterior(model, family, expert, agent=cfg.demos.agent, alpha=cfg.demos.alpha,
                                              initial=start, chains=m.reference_chains, warmup=m.reference_draws,
                                              draws=m.reference_draws, seed=seed)
        except ValueError as exc:  # no start explains the data: say so in the config's terms
            if start is not None or not str(exc).startswith("initial:"):
                raise
            raise ValueError(f"metrics.reference: got 'exact', but the truth lies outside the prior box and none of "
                             f"{4 * m.reference_chains} prior draws explains the expert's pairs; expected a truth "
                             "inside reward.prior (or more reference_chains)") from None
        dg = ref.diagnostics
        record = {"method": "exact", "sampler": "rwm", "chains": m.reference_chains, "draws": m.reference_draws,
                  "r_hat_max": dg["r_hat_max"], "ess_bulk_min": dg["ess_bulk_min"], "solves": dg["solves"]}
        if not dg["r_hat_max"] <= R_HAT_WARN:  # NaN too
            warnings.warn(f"metrics.reference: the sampled exact reference has R-hat {dg['r_hat_max']:.3g} (above "
                          f"{R_HAT_WARN}), its chains have not mixed; raise metrics.reference_draws (now "
                          f"{m.reference_draws}) before reading its figures", UserWarning, stacklevel=2)
    record.update(nevd=float(normalized_evd(model, reward, ref.mean_reward)),
                  posterior_mean_params=ref.mean_params.tolist())
    for key, post in posteriors.items():
        metrics = entry["methods"][key]["metrics"]
        w1 = reference_distance(post, ref)
        metrics.update(w1_exact_rewards=w1["rewards"], nevd_minus_exact=metrics["nevd"] - record["nevd"])
        if "params" in w1:
            metrics["w1_exact_params"] = w1["params"]
    entry["reference"] = dict(record, runtime_s=time.perf_counter() - t0)
    return entry


def _start(family: RewardFamily, truth: Tensor | None) -> Tensor | None:
    """The truth's parameters as a starting point where the prior box holds them (else prior draws only)."""
    if truth is None or truth.shape != (family.dim,) or not bool(family.in_support(truth[None].double()).all()):
        return None
    return truth


__all__ = ["attach_exact_reference", "expert_log_likelihood", "reference_distance", "reference_posterior",
           "sampled_reference_posterior"]