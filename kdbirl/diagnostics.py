"""MCMC diagnostics for every method: R-hat, bulk and tail ESS, cost per effective sample.

One home and one vocabulary. Every sampler in the project (KD-BIRL's NUTS and
HMC, BIRL's PolicyWalk, the population samplers) reports its chains through
:func:`chain_diagnostics`, whose dict always has the keys of
:data:`DIAGNOSTIC_KEYS`:

- ``r_hat``: rank-normalised split R-hat per parameter (the larger of the
  bulk and the folded, "tail", R-hat), NaN below two chains;
- ``ess_bulk`` and ``ess_tail``: bulk ESS (of the rank-normalised split
  chains) and tail ESS (the smaller ESS of the indicators ``x <= q_0.05`` and
  ``x <= q_0.95``) per parameter;
- ``seconds_per_ess``: wall seconds over the smallest bulk ESS, ``inf`` when
  that ESS is zero (never a clamped tiny denominator);
- ``num_chains``, ``num_samples`` (draws per chain), ``divergences`` and
  ``accept_prob`` (``None`` for a method that has no such notion);
- summaries ``r_hat_max``, ``ess_bulk_min``, ``ess_tail_min`` over the
  parameters (NaN entries skipped), and ``r_hat_nested`` where a superchain
  assignment is given.

The estimators are those of Vehtari, Gelman, Simpson, Carpenter and Buerkner
(2021), "Rank-normalization, folding, and localization", computed exactly as
ArviZ computes them (tests compare to ArviZ to 1e-6): chains split in
halves (an odd draw count drops the middle draw), average ranks over all
draws of a parameter, the normal scores ``Phi^-1((r - 3/8) / (S + 1/4))``,
autocovariances by FFT, Geyer's initial positive sequence truncation made
monotone, and ``tau >= 1 / log10(S)``. Nested R-hat follows Margossian,
Hoffman, Sountsov, Riou-Durand, Vehtari and Gelman (2024) as ``arviz-stats``
computes ``rhat_nested`` (rank-normalised, split, bulk and folded).

Why not ArviZ or Pyro: ArviZ is an optional extra (``kdbirl[arviz]``) with a
heavy dependency tree (xarray, pandas, scipy), and it loops per parameter in
Python; Pyro's ``effective_sample_size`` is not rank-normalised and builds an
``N x N`` mask per parameter, tens of gigabytes for a BIRL chain of 18,000
draws of 1,024 rewards. Here every step is vectorised over parameters in
torch: ``O(C N d log(C N))`` time and ``O(C N d)`` memory.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

DIAGNOSTIC_KEYS = ("r_hat", "ess_bulk", "ess_tail", "seconds_per_ess", "num_chains", "num_samples",
                   "divergences", "accept_prob")
"""Keys every method's diagnostics dict carries (see the module docstring)."""

MIN_DRAWS = 4
"""Fewer draws per chain than this give NaN for every diagnostic (ArviZ's rule)."""

TAIL_PROBS = (0.05, 0.95)
"""Quantiles whose indicator chains give the tail ESS."""


def as_chains(samples: Tensor | np.ndarray, name: str = "samples") -> tuple[Tensor, bool]:
    """Draws as a float64 ``[C, N, d]`` tensor.

    Args:
        samples: ``[C, N]`` (one parameter) or ``[C, N, d]`` draws, torch or numpy.
        name: the argument's name in the error message.

    Returns:
        The ``[C, N, d]`` tensor and whether the input had no parameter axis.

    Raises:
        ValueError: for another number of dimensions or an empty chain axis.
    """
    x = torch.as_tensor(np.asarray(samples) if not isinstance(samples, Tensor) else samples.detach())
    if x.ndim not in (2, 3) or x.shape[0] < 1 or (x.ndim == 3 and x.shape[2] < 1):
        raise ValueError(f"{name}: got shape {tuple(x.shape)}, expected [chains >= 1, draws] or "
                         "[chains >= 1, draws, d >= 1]")
    x = x.to(torch.float64)
    return (x.unsqueeze(-1), True) if x.ndim == 2 else (x, False)


def _per_parameter(values: Tensor, scalar: bool) -> Tensor:
    return values[0] if scalar else values


def _split(x: Tensor) -> Tensor:
    """``[C, N, d] -> [2C, N // 2, d]``: first halves, then second halves."""
    half = x.shape[1] // 2
    return torch.cat([x[:, :half], x[:, x.shape[1] - half:]])


def _pooled_quantile(x: Tensor, probs: Sequence[float]) -> Tensor:
    """Quantiles ``[len(probs), d]`` of all draws of each parameter.

    Hyndman and Fan's type 7 (linear interpolation), written in the same
    floating-point steps as the ``mquantiles(alphap=1, betap=1)`` ArviZ calls,
    so the tail indicators ``x <= q`` agree with ArviZ's draw for draw. By
    hand because ``torch.quantile`` refuses inputs of more than 2**24 entries.
    """
    flat = x.reshape(-1, x.shape[-1]).sort(dim=0).values
    n = flat.shape[0]
    out = []
    for p in probs:
        h = n * p + (1 - p)
        j = math.floor(h)
        g = h - j
        out.append((1 - g) * flat[min(max(j - 1, 0), n - 1)] + g * flat[min(max(j, 0), n - 1)])
    return torch.stack(out)


def _pooled_median(x: Tensor) -> Tensor:
    """``[d]`` median of all draws of each parameter (the mean of the middle two, as numpy)."""
    flat = x.reshape(-1, x.shape[-1]).sort(dim=0).values
    n = flat.shape[0]
    return flat[n // 2] if n % 2 else (flat[n // 2 - 1] + flat[n // 2]) / 2


def _z_scale(x: Tensor) -> Tensor:
    """Normal scores of the average ranks of all draws of each parameter, ``[M, n, d]``."""
    flat = x.reshape(-1, x.shape[-1])
    T = flat.shape[0]
    values, order = flat.sort(dim=0)
    pos = torch.arange(T, dtype=torch.float64).unsqueeze(1).expand_as(values)
    step = values[1:] != values[:-1]  # [T - 1, d]: a new value starts at row i + 1
    first = torch.cat([torch.ones_like(step[:1]), step])
    last = torch.cat([step, torch.ones_like(step[:1])])
    start = torch.cummax(torch.where(first, pos, 0.0), dim=0).values
    end = torch.cummin(torch.where(last, pos, float(T - 1)).flip(0), dim=0).values.flip(0)
    ranks = torch.empty_like(flat).scatter_(0, order, (start + end) / 2 + 1)  # ties share their mean rank
    return torch.special.ndtri((ranks - 3 / 8) / (T + 1 / 4)).reshape(x.shape)


def _autocovariance(x: Tensor) -> Tensor:
    """Biased autocovariance along the draws by FFT, ``[C, n, d] -> [C, n, d]``."""
    n = x.shape[1]
    centred = x - x.mean(dim=1, keepdim=True)
    f = torch.fft.rfft(centred, n=2 * n, dim=1)
    return torch.fft.irfft(f * f.conj(), n=2 * n, dim=1)[:, :n] / n


def _ess(x: Tensor) -> Tensor:
    """Multi-chain ESS ``[d]`` of ``[C, n, d]`` chains (Geyer's initial monotone sequence).

    ArviZ walks the autocorrelation pairs ``P_j = rho_2j + rho_2j+1`` one
    parameter at a time; the same truncation vectorised: ``J`` is the first
    pair that is not positive (or the last pair the walk reaches), the
    running minimum of ``P_0 .. P_J-1`` gives the monotone sequence, and
    ``rho_2J`` is added once when it is positive (or when pair ``J`` was kept).
    """
    C, n, d = x.shape
    acov = _autocovariance(x)
    mean_var = acov[:, 0].mean(0) * n / (n - 1)
    var_plus = mean_var * (n - 1) / n
    if C > 1:
        var_plus = var_plus + x.mean(1).var(0)
    rho = 1 - (mean_var - acov.mean(0)) / var_plus  # [n, d]
    rho[0] = 1.0
    jmax = max((n - 3) // 2, 0)  # the last pair the walk can reach
    pairs = rho[: 2 * (jmax + 1)].reshape(jmax + 1, 2, d)
    sums = pairs.sum(1)  # [jmax + 1, d]
    nonpositive = sums <= 0
    J = torch.where(nonpositive.any(0), nonpositive.to(torch.int64).argmax(0), jmax)  # [d]
    kept = torch.arange(jmax + 1).unsqueeze(1) < J
    monotone = torch.where(kept, torch.cummin(sums, dim=0).values, 0.0).sum(0)
    even_J = pairs[:, 0].gather(0, J.unsqueeze(0))[0]
    sum_J = sums.gather(0, J.unsqueeze(0))[0]
    tail = torch.where((even_J > 0) | (sum_J >= 0), even_J, 0.0)
    tau = (-1 + 2 * monotone + tail).clamp(min=1 / math.log10(C * n))
    ess = C * n / tau
    ess = torch.where(torch.isnan(rho).any(0), math.nan, ess)
    constant = (x.amax((0, 1)) - x.amin((0, 1))) < np.finfo(np.float64).resolution
    return torch.where(constant, float(C * n), ess)


def _finite_mask(x: Tensor) -> Tensor:
    """``[d]``: parameters with only finite draws (the others get NaN diagnostics)."""
    return torch.isfinite(x).all(1).all(0)


def _undefined(x: Tensor) -> Tensor:
    return torch.full((x.shape[2],), math.nan, dtype=torch.float64)


def _guard(x: Tensor, values: Tensor) -> Tensor:
    return torch.where(_finite_mask(x), values, math.nan)


def ess_bulk(samples: Tensor | np.ndarray) -> Tensor:
    """Bulk effective sample size: the ESS of the rank-normalised split chains.

    Args:
        samples: ``[C, N]`` or ``[C, N, d]`` draws.

    Returns:
        ``[]`` or ``[d]`` ESS; NaN for ``N < 4`` or a parameter with a
        non-finite draw; ``C * N`` for a parameter that never moves (ArviZ's convention).
    """
    x, scalar = as_chains(samples)
    if x.shape[1] < MIN_DRAWS:
        return _per_parameter(_undefined(x), scalar)
    clean = torch.nan_to_num(x)
    return _per_parameter(_guard(x, _ess(_z_scale(_split(clean)))), scalar)


def ess_tail(samples: Tensor | np.ndarray, probs: tuple[float, float] = TAIL_PROBS) -> Tensor:
    """Tail effective sample size: the smaller ESS of the split indicator
    chains ``x <= q_p`` for ``p`` in ``probs`` (the pooled quantiles).

    Args:
        samples: ``[C, N]`` or ``[C, N, d]`` draws.
        probs: the two tail probabilities.

    Returns:
        ``[]`` or ``[d]`` ESS (NaN as in :func:`ess_bulk`).
    """
    x, scalar = as_chains(samples)
    if not (len(probs) == 2 and all(0.0 < p < 1.0 for p in probs)):
        raise ValueError(f"probs: got {probs!r}, expected two probabilities in (0, 1)")
    if x.shape[1] < MIN_DRAWS:
        return _per_parameter(_undefined(x), scalar)
    clean = torch.nan_to_num(x)
    q = _pooled_quantile(clean, probs)  # [2, d]
    ess = torch.minimum(*(_ess(_split((clean <= q[i]).to(torch.float64))) for i in range(2)))
    return _per_parameter(_guard(x, ess), scalar)


def _rhat_basic(z: Tensor) -> Tensor:
    """Gelman-Rubin R-hat ``[d]`` of ``[M, n, d]`` chains."""
    n = z.shape[1]
    between = n * z.mean(1).var(0)
    within = z.var(1).mean(0)
    return torch.sqrt((between / within + n - 1) / n)


def _folded(split: Tensor) -> Tensor:
    return (split - _pooled_median(split)).abs()


def r_hat(samples: Tensor | np.ndarray) -> Tensor:
    """Rank-normalised split R-hat: the larger of the bulk R-hat (normal
    scores of the split chains) and the tail R-hat (normal scores of the split
    chains folded about their median).

    Args:
        samples: ``[C, N]`` or ``[C, N, d]`` draws.

    Returns:
        ``[]`` or ``[d]`` R-hat; NaN for ``C < 2``, ``N < 4``, a parameter that
        never moves or one with a non-finite draw.
    """
    x, scalar = as_chains(samples)
    if x.shape[1] < MIN_DRAWS or x.shape[0] < 2:
        return _per_parameter(_undefined(x), scalar)
    split = _split(torch.nan_to_num(x))
    rhat = torch.maximum(_rhat_basic(_z_scale(split)), _rhat_basic(_z_scale(_folded(split))))
    return _per_parameter(_guard(x, rhat), scalar)


def _check_superchains(superchains: Sequence[int] | Tensor | np.ndarray, num_chains: int) -> Tensor:
    ids = torch.as_tensor(np.asarray(superchains))
    if ids.ndim != 1 or ids.numel() != num_chains or ids.is_floating_point() or ids.is_complex():
        raise ValueError(f"superchains: got {np.asarray(superchains).tolist()!r}, expected {num_chains} "
                         "integer superchain labels, one per chain")
    _, inverse, counts = torch.unique(ids, return_inverse=True, return_counts=True)
    if counts.numel() < 2 or bool((counts != counts[0]).any()):
        raise ValueError(f"superchains: got {ids.tolist()!r}, expected at least two superchains "
                         "with the same number of chains each")
    return inverse


def _rhat_nested_basic(z: Tensor, group: Tensor) -> Tensor:
    """Nested R-hat ``[d]`` of ``[M, n, d]`` chains in superchains ``group [M]``
    (Margossian et al. 2024, eq. 6-8): ``sqrt(1 + B_nu / W_nu)``."""
    K = int(group.max()) + 1
    per = z.shape[0] // K
    onehot = torch.nn.functional.one_hot(group, K).to(torch.float64).T / per  # [K, M], rows average
    chain_mean, chain_var = z.mean(1), z.var(1)  # [M, d]
    super_mean = onehot @ chain_mean  # [K, d]
    within = onehot @ chain_var  # [K, d]; split chains have n >= 2 draws
    if per > 1:
        within = within + (onehot @ (chain_mean - super_mean[group]).square()) * per / (per - 1)
    return torch.sqrt(1 + super_mean.var(0) / within.mean(0))


def r_hat_nested(samples: Tensor | np.ndarray, superchains: Sequence[int] | Tensor | np.ndarray) -> Tensor:
    """Nested R-hat for many short chains grouped in superchains.

    Chains of one superchain should start from the same point; the statistic
    compares superchain means with the within-superchain spread (chains' own
    variance plus their means' spread), after the same splitting, rank
    normalisation and folding as :func:`r_hat` (the halves of a chain stay in
    its superchain). ``arviz-stats``' ``rhat_nested(method="rank")`` is the reference.

    Args:
        samples: ``[C, N]`` or ``[C, N, d]`` draws.
        superchains: ``[C]`` integer label of each chain's superchain; at
            least two superchains of equal size.

    Returns:
        ``[]`` or ``[d]`` nested R-hat (NaN as in :func:`r_hat`).
    """
    x, scalar = as_chains(samples)
    group = _check_superchains(superchains, x.shape[0])
    if x.shape[1] < MIN_DRAWS:
        return _per_parameter(_undefined(x), scalar)
    split = _split(torch.nan_to_num(x))
    group = torch.cat([group, group])
    rhat = torch.maximum(_rhat_nested_basic(_z_scale(split), group),
                         _rhat_nested_basic(_z_scale(_folded(split)), group))
    return _per_parameter(_guard(x, rhat), scalar)


def seconds_per_ess(seconds: float, ess: float | Tensor | np.ndarray) -> float:
    """Wall time per effective sample of the worst-mixing parameter.

    Args:
        seconds: sampling wall time (non-negative, finite).
        ess: an ESS or ``[d]`` per-parameter ESS; the smallest is used.

    Returns:
        ``seconds / min(ess)``; ``inf`` when that ESS is zero or negative, NaN
        when an ESS is NaN (undefined, not slow).
    """
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not 0.0 <= seconds < math.inf:
        raise ValueError(f"seconds: got {seconds!r}, expected a finite number >= 0")
    e = torch.as_tensor(np.asarray(ess) if not isinstance(ess, Tensor) else ess, dtype=torch.float64).reshape(-1)
    if e.numel() == 0:
        raise ValueError("ess: got an empty tensor, expected at least one effective sample size")
    if bool(torch.isnan(e).any()):
        return math.nan
    worst = float(e.min())
    return float(seconds) / worst if worst > 0 else math.inf


def _extreme(x: Tensor, *, largest: bool) -> float:
    finite = x[~torch.isnan(x)]
    if finite.numel() == 0:
        return math.nan
    return float(finite.max() if largest else finite.min())


def chain_diagnostics(samples: Tensor | np.ndarray, *, seconds: float,
                      divergences: int | None = None, accept_prob: float | None = None,
                      superchains: Sequence[int] | Tensor | np.ndarray | None = None) -> dict[str, Any]:
    """All diagnostics of one run in the shared vocabulary (:data:`DIAGNOSTIC_KEYS`).

    Args:
        samples: ``[C, N, d]`` (or ``[C, N]``) post-warm-up draws.
        seconds: the sampling wall time behind them.
        divergences: divergent transitions (Hamiltonian samplers), ``None`` otherwise.
        accept_prob: mean acceptance probability (or rate), ``None`` if the method has none.
        superchains: optional ``[C]`` superchain labels; adds ``r_hat_nested``.

    Returns:
        A JSON-ready dict: per-parameter lists ``r_hat``, ``ess_bulk``,
        ``ess_tail`` (and ``r_hat_nested``), their summaries ``r_hat_max``,
        ``ess_bulk_min``, ``ess_tail_min`` (``r_hat_nested_max``), and
        ``seconds_per_ess``, ``num_chains``, ``num_samples``,
        ``divergences``, ``accept_prob``.
    """
    x, _ = as_chains(samples)
    rhat, bulk, tail = r_hat(x), ess_bulk(x), ess_tail(x)
    out: dict[str, Any] = {
        "r_hat": rhat.tolist(), "ess_bulk": bulk.tolist(), "ess_tail": tail.tolist(),
        "r_hat_max": _extreme(rhat, largest=True), "ess_bulk_min": _extreme(bulk, largest=False),
        "ess_tail_min": _extreme(tail, largest=False),
        "seconds_per_ess": seconds_per_ess(seconds, _extreme(bulk, largest=False)),
        "num_chains": int(x.shape[0]), "num_samples": int(x.shape[1]),
        "divergences": None if divergences is None else int(divergences),
        "accept_prob": None if accept_prob is None else float(accept_prob),
    }
    if superchains is not None:
        nested = r_hat_nested(x, superchains)
        out.update(r_hat_nested=nested.tolist(), r_hat_nested_max=_extreme(nested, largest=True))
    return out
