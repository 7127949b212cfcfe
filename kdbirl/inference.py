"""Posterior inference for KD-BIRL through Pyro (METHODS.md section 5).

One Pyro model, ``p(theta) * exp(log L_CKDE(theta))``, drives every route:

- MCMC (NUTS or HMC, :func:`run_mcmc`), chains run one after another by
  default (a 2-core machine gains nothing from Pyro's worker processes, and
  sequential chains keep seeding exact), with split R-hat, effective sample
  size, divergences and acceptance rate;
- SVI (:func:`run_svi`) with ``AutoNormal``, ``AutoMultivariateNormal`` or an
  inverse-autoregressive-flow guide, ``ClippedAdam``, the ELBO trace and a
  convergence stop;
- the exact posterior on a parameter grid (:func:`grid_posterior`) for
  ``d <= 3``, using the batched likelihood.

Pyro's global state is handled: every run works in its own parameter-store
scope (so runs never see each other's parameters), seeds are set per run,
and JIT is off unless asked for.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import pyro
import pyro.distributions as dist
import torch
from pyro.infer import HMC, MCMC, NUTS, SVI, Trace_ELBO
from pyro.infer.autoguide import AutoIAFNormal, AutoMultivariateNormal, AutoNormal
from pyro.ops.stats import effective_sample_size, split_gelman_rubin
from pyro.optim import ClippedAdam
from torch import Tensor
from tqdm.auto import tqdm

from kdbirl._validate import check_float, check_int, check_seed
from kdbirl.rewards import RewardFamily

Prior = Literal["uniform", "gaussian"]
SITE = "theta"


def prior_distribution(family: RewardFamily, prior: Prior = "uniform", prior_scale: float = 1.0,
                       dtype: torch.dtype = torch.float64) -> dist.Distribution:
    """The prior over parameters ``[d]``: the family's uniform box (the paper's
    choice) or an isotropic Gaussian centred on the box's centre."""
    low, high = family.low.to(dtype), family.high.to(dtype)
    if prior == "uniform":
        return dist.Uniform(low, high).to_event(1)
    if prior == "gaussian":
        check_float("prior_scale", prior_scale, low=0.0, low_open=True)
        return dist.Normal((low + high) / 2, torch.full_like(low, prior_scale)).to_event(1)
    raise ValueError(f"prior: got {prior!r}, expected 'uniform' or 'gaussian'")


def make_model(log_likelihood: Callable[[Tensor], Tensor], prior: dist.Distribution) -> Callable[[], Tensor]:
    """The Pyro model: ``theta ~ prior``; ``pyro.factor`` carries ``log L(theta)``.

    Args:
        log_likelihood: ``theta [..., d] -> [...]`` (e.g. a :class:`CKDELikelihood`
            with its expert set cached).
        prior: distribution over ``[d]``.
    """

    def model() -> Tensor:
        theta = pyro.sample(SITE, prior)
        pyro.factor("ckde_log_likelihood", log_likelihood(theta))
        return theta

    return model


def _chain_diagnostics(chains: Tensor) -> dict[str, Any]:
    """Split R-hat and ESS per coordinate of ``chains [C, N, d]``."""
    ess = effective_sample_size(chains, chain_dim=0, sample_dim=1)
    out: dict[str, Any] = {"ess": ess.tolist(), "ess_min": float(ess.min())}
    if chains.shape[1] >= 4:
        rhat = split_gelman_rubin(chains, chain_dim=0, sample_dim=1)
        out.update(r_hat=rhat.tolist(), r_hat_max=float(rhat.max()))
    return out


@dataclass
class InferenceResult:
    """Samples and diagnostics of one inference run."""

    samples: Tensor
    """``[C, N, d]`` parameter samples, chain-major (``C = 1`` for SVI)."""
    diagnostics: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0


def run_mcmc(
    model: Callable[[], Tensor],
    *,
    kernel: Literal["nuts", "hmc"] = "nuts",
    num_samples: int = 1000,
    warmup_steps: int = 500,
    num_chains: int = 1,
    target_accept_prob: float = 0.8,
    step_size: float = 0.1,
    num_steps: int = 10,
    max_tree_depth: int = 10,
    jit_compile: bool = False,
    seed: int = 0,
    show_progress: bool = True,
) -> InferenceResult:
    """Sample with NUTS or HMC, one chain after another.

    Chain ``c`` is seeded with ``seed + c``. HMC uses ``num_steps`` leapfrog
    steps with an adapted step size; NUTS adapts both step size and a diagonal
    mass matrix during warm-up, to ``target_accept_prob``.
    """
    num_samples = check_int("num_samples", num_samples, minimum=1)
    warmup_steps = check_int("warmup_steps", warmup_steps, minimum=0)
    num_chains = check_int("num_chains", num_chains, minimum=1)
    check_float("target_accept_prob", target_accept_prob, low=0.0, high=1.0, low_open=True, high_open=True)
    seed = check_seed("seed", seed)
    if kernel not in ("nuts", "hmc"):
        raise ValueError(f"kernel: got {kernel!r}, expected 'nuts' or 'hmc'")
    chains, divergences, accept = [], [], []
    t0 = time.perf_counter()
    for c in range(num_chains):
        pyro.set_rng_seed(seed + c)
        with pyro.get_param_store().scope():
            if kernel == "nuts":
                k = NUTS(model, target_accept_prob=target_accept_prob, max_tree_depth=max_tree_depth,
                         jit_compile=jit_compile, ignore_jit_warnings=True)
            else:
                k = HMC(model, step_size=step_size, num_steps=num_steps, target_accept_prob=target_accept_prob,
                        jit_compile=jit_compile, ignore_jit_warnings=True)
            mcmc = MCMC(k, num_samples=num_samples, warmup_steps=warmup_steps, num_chains=1,
                        disable_progbar=not show_progress)
            mcmc.run()
            chains.append(mcmc.get_samples()[SITE].detach())
            diag = mcmc.diagnostics()
            divergences.append(len(diag.get("divergences", {}).get("chain 0", [])))
            accept.append(float(diag.get("acceptance rate", {}).get("chain 0", float("nan"))))
    samples = torch.stack(chains)
    seconds = time.perf_counter() - t0
    diagnostics = _chain_diagnostics(samples)
    diagnostics.update(kernel=kernel, num_chains=num_chains, num_samples=num_samples, warmup_steps=warmup_steps,
                       divergences=int(sum(divergences)), acceptance_rate=sum(accept) / len(accept),
                       ess_per_second=diagnostics["ess_min"] / seconds,
                       seconds_per_effective_sample=seconds / max(diagnostics["ess_min"], 1e-12))
    return InferenceResult(samples, diagnostics, seconds)


def _make_guide(model: Callable[[], Tensor], guide: str, flow_transforms: int, flow_hidden: int):
    if guide == "normal":
        return AutoNormal(model)
    if guide == "mvn":
        return AutoMultivariateNormal(model)
    if guide == "flow":
        return AutoIAFNormal(model, num_transforms=flow_transforms, hidden_dim=[flow_hidden])
    raise ValueError(f"guide: got {guide!r}, expected 'normal', 'mvn' or 'flow'")


def run_svi(
    model: Callable[[], Tensor],
    *,
    guide: Literal["normal", "mvn", "flow"] = "mvn",
    num_steps: int = 3000,
    lr: float = 0.02,
    clip_norm: float = 10.0,
    num_particles: int = 8,
    num_samples: int = 1000,
    convergence_window: int = 200,
    convergence_tol: float = 1e-3,
    flow_transforms: int = 2,
    flow_hidden: int = 32,
    seed: int = 0,
    show_progress: bool = True,
) -> InferenceResult:
    """Fit a variational guide with ``ClippedAdam`` and draw ``num_samples``.

    Stops early when the mean loss of the last ``convergence_window`` steps
    differs from the window before by less than ``convergence_tol`` times
    the loss scale (``max(1, |mean|)``); the full ELBO trace is returned.
    """
    num_steps = check_int("num_steps", num_steps, minimum=1)
    check_float("lr", lr, low=0.0, low_open=True)
    convergence_window = check_int("convergence_window", convergence_window, minimum=1)
    seed = check_seed("seed", seed)
    pyro.set_rng_seed(seed)
    t0 = time.perf_counter()
    with pyro.get_param_store().scope():
        g = _make_guide(model, guide, flow_transforms, flow_hidden)
        svi = SVI(model, g, ClippedAdam({"lr": lr, "clip_norm": clip_norm}),
                  Trace_ELBO(num_particles=num_particles, vectorize_particles=True))
        losses: list[float] = []
        converged = False
        bar = tqdm(range(num_steps), desc=f"SVI ({guide})", disable=not show_progress)
        for step in bar:
            losses.append(float(svi.step()))
            w = convergence_window
            if step % 50 == 0:
                bar.set_postfix(loss=f"{losses[-1]:.3f}")
            if len(losses) >= 2 * w:
                recent, before = sum(losses[-w:]) / w, sum(losses[-2 * w:-w]) / w
                if abs(recent - before) < convergence_tol * max(1.0, abs(recent)):
                    converged = True
                    break
        bar.close()
        with torch.no_grad():  # the guide's __call__ returns constrained draws for every guide kind
            samples = torch.stack([g()[SITE] for _ in range(check_int("num_samples", num_samples, minimum=1))])
    seconds = time.perf_counter() - t0
    diagnostics = {"guide": guide, "elbo": [-x for x in losses], "steps": len(losses), "converged": converged,
                   "final_elbo": -sum(losses[-min(len(losses), 100):]) / min(len(losses), 100)}
    return InferenceResult(samples.detach()[None], diagnostics, seconds)


@dataclass
class GridPosterior:
    """The exact posterior on a parameter grid."""

    axes: list[Tensor]
    """``d`` tensors of grid coordinates, one per parameter."""
    points: Tensor
    """``[G, d]`` the grid points (``G = prod(len(axis))``), ``meshgrid`` order ``ij``."""
    log_density: Tensor
    """``[G]`` unnormalised log posterior."""
    probs: Tensor
    """``[G]`` normalised posterior masses."""

    @property
    def mean(self) -> Tensor:
        return self.probs @ self.points

    @property
    def std(self) -> Tensor:
        return (self.probs @ (self.points - self.mean).pow(2)).sqrt()

    def grid(self) -> Tensor:
        """Masses shaped like the grid ``[n_1, ..., n_d]``."""
        return self.probs.reshape([len(a) for a in self.axes])


def grid_posterior(
    log_likelihood: Callable[[Tensor], Tensor],
    family: RewardFamily,
    *,
    resolution: int = 101,
    prior: Prior = "uniform",
    prior_scale: float = 1.0,
    batch_size: int = 65536,
) -> GridPosterior:
    """Evaluate and normalise the posterior on a regular grid over the prior box.

    Args:
        log_likelihood: ``theta [B, d] -> [B]``.
        family: the reward family (``d <= 3``), whose box spans the grid.
        resolution: points per axis, end points included.
        batch_size: grid points per likelihood call.
    """
    if family.dim > 3:
        raise ValueError(f"family.dim: got {family.dim}, expected at most 3 for a grid posterior")
    resolution = check_int("resolution", resolution, minimum=2)
    axes = [torch.linspace(float(lo), float(hi), resolution, dtype=torch.float64)
            for lo, hi in zip(family.low, family.high)]
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, family.dim)
    prior_d = prior_distribution(family, prior, prior_scale)
    with torch.no_grad():
        loglik = torch.cat([log_likelihood(points[i:i + batch_size]).to(torch.float64)
                            for i in range(0, points.shape[0], batch_size)])
        log_density = loglik + prior_d.log_prob(points)
    probs = torch.softmax(log_density, dim=0)
    return GridPosterior(axes, points, log_density, probs)


def resample_grid(grid: GridPosterior, n: int, seed: int = 0) -> Tensor:
    """``n`` draws ``[n, d]`` from the grid posterior (multinomial over points)."""
    gen = torch.Generator().manual_seed(check_seed("seed", seed))
    idx = torch.multinomial(grid.probs, n, replacement=True, generator=gen)
    return grid.points[idx]


__all__ = [
    "GridPosterior", "InferenceResult", "grid_posterior", "make_model", "prior_distribution", "resample_grid",
    "run_mcmc", "run_svi",
]
