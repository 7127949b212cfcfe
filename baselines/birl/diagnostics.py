"""MCMC diagnostics of PolicyWalk chains: effective sample size and R-hat.

R-hat is Pyro's split Gelman-Rubin. The effective sample size follows the
same estimator as ``pyro.ops.stats.effective_sample_size`` (Geyer's initial
monotone sequence on Stan's multi-chain autocorrelation), but with
``torch.cummin``: Pyro's version builds an ``N x N`` mask per parameter,
which for a default BIRL chain (18,000 draws of 64 or more rewards) would
need tens of gigabytes. This one is ``O(C N d log N)`` time, ``O(C N d)`` memory.
This helper belongs in ``kdbirl`` next to the other methods' diagnostics.
"""
from __future__ import annotations

import torch
from pyro.ops.stats import autocovariance, split_gelman_rubin
from torch import Tensor


def effective_sample_size(chains: Tensor) -> Tensor:
    """Effective sample size per parameter.

    Args:
        chains: ``[C, N, d]`` draws, ``N >= 2``.

    Returns:
        ``[d]`` ESS (NaN for a parameter that never moves).
    """
    C, N = chains.shape[0], chains.shape[1]
    chain_var = chains.var(dim=1)  # [C, d]
    within = chain_var.mean(0)
    pooled = (N - 1) / N * within
    if C > 1:
        pooled = pooled + chains.mean(1).var(0)
    else:
        within = pooled  # then rho_k is the chain's own autocorrelation
    rho = (pooled - within + autocovariance(chains, dim=1).mean(0)) / pooled  # [N, d]
    rho[0] = 1.0
    pairs = rho[: 2 * (N // 2)].reshape(N // 2, 2, -1).sum(1)  # Geyer's Gamma_t
    tau = -1 + 2 * pairs[0]
    if pairs.shape[0] > 1:
        tau = tau + 2 * torch.cummin(pairs[1:].clamp(min=0), dim=0).values.sum(0)
    return C * N / tau


def chain_diagnostics(chains: Tensor) -> dict[str, float | list[float]]:
    """ESS (any number of chains) and split R-hat (two or more chains).

    Args:
        chains: ``[C, N, d]`` draws; nothing is computed for ``N < 4``.

    Returns:
        ``ess``, ``ess_min`` and, from two chains, ``rhat``, ``rhat_max``;
        the extremes skip NaN entries (parameters that never moved).
    """
    out: dict[str, float | list[float]] = {}
    if chains.shape[1] < 4:
        return out
    ess = effective_sample_size(chains)
    out.update(ess=ess.tolist(), ess_min=_finite_extreme(ess, largest=False))
    if chains.shape[0] >= 2:
        rhat = split_gelman_rubin(chains, chain_dim=0, sample_dim=1)
        out.update(rhat=rhat.tolist(), rhat_max=_finite_extreme(rhat, largest=True))
    return out


def _finite_extreme(x: Tensor, *, largest: bool) -> float:
    finite = x[torch.isfinite(x)]
    if finite.numel() == 0:
        return float("nan")
    return float(finite.max() if largest else finite.min())
