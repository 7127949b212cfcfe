"""Tests of SBC ranks: are they uniform on ``{0, ..., L}``? (METHODS.md section 10).

Pure functions on rank tensors, used by :mod:`kdbirl.studies.sbc` and usable
on ranks from anywhere:

- :func:`chi_square_test`: Pearson's chi-square on equal bins of the ranks.
- :func:`ecdf_test`: the simultaneous band of Saeilynoja, Buerkner and Vehtari
  (2022) for the ECDF of the fractional ranks, calibrated by simulation (their
  "simulation" variant): a pointwise two-sided binomial level ``gamma`` is
  chosen so that ``N`` uniform ranks stay inside every pointwise interval with
  probability ``1 - alpha``. The test's p-value is the share of simulated
  uniform rank sets whose smallest pointwise p-value is at most the observed
  one, so the band and the p-value come from the same simulation.
- :func:`coverage_from_ranks`: empirical coverage of central credible
  intervals read off the ranks.
- :func:`mean_resultant_length`: the circular contraction of a direction.

scipy is not a dependency, so the chi-square and binomial tails are written
here with torch's incomplete gamma and log-gamma functions (a few lines each).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from kdbirl.validate import check_float, check_int, check_seed

COVERAGE_LEVELS: tuple[float, ...] = (0.5, 0.8, 0.9, 0.95)
"""Central credible levels whose coverage every SBC summary reports."""


def _check_ranks(ranks: Tensor, num_draws: int) -> tuple[Tensor, int]:
    L = check_int("num_draws", num_draws, minimum=1)
    k = torch.as_tensor(ranks).reshape(-1).long()
    if k.numel() == 0:
        raise ValueError("ranks: got none, expected at least one rank")
    if ((k < 0) | (k > L)).any():
        raise ValueError(f"ranks: expected integers in [0, {L}]")
    return k, L


def default_bins(num_ranks: int, num_draws: int) -> int:
    """Bins for a rank histogram: the largest divisor of ``L + 1`` that leaves
    at least 5 expected ranks per bin (Pearson's rule), at most 20."""
    n = check_int("num_ranks", num_ranks, minimum=1)
    L = check_int("num_draws", num_draws, minimum=1)
    best = 1
    for b in range(1, min(20, L + 1) + 1):
        if (L + 1) % b == 0 and n / b >= 5:
            best = b
    return best


@dataclass(frozen=True)
class ChiSquareResult:
    """Pearson's chi-square test of uniform rank bins."""

    statistic: float
    dof: int
    p_value: float
    counts: tuple[int, ...]
    """Rank counts per bin (bin ``b`` holds ranks ``k`` with ``floor(k B / (L + 1)) == b``)."""


def chi_square_sf(statistic: float, dof: int) -> float:
    """Upper tail ``P(X >= statistic)`` of a chi-square with ``dof`` degrees of freedom."""
    dof = check_int("dof", dof, minimum=1)
    x = torch.tensor(max(float(statistic), 0.0), dtype=torch.float64)
    return float(torch.special.gammaincc(torch.tensor(dof / 2, dtype=torch.float64), x / 2))


def chi_square_test(ranks: Tensor, num_draws: int, bins: int | None = None) -> ChiSquareResult:
    """Chi-square test that ``ranks`` are uniform on ``{0, ..., num_draws}``.

    Args:
        ranks: ``[N]`` integer ranks.
        num_draws: ``L``, posterior draws per rank.
        bins: equal bins of the ranks; must divide ``L + 1`` (so that every
            bin holds the same number of rank values); default
            :func:`default_bins`.
    """
    k, L = _check_ranks(ranks, num_draws)
    B = default_bins(k.numel(), L) if bins is None else check_int("bins", bins, minimum=1)
    if (L + 1) % B:
        raise ValueError(f"bins: got {B}, expected a divisor of num_draws + 1 = {L + 1}")
    counts = torch.bincount(k * B // (L + 1), minlength=B).to(torch.float64)
    expected = k.numel() / B
    stat = float(((counts - expected) ** 2 / expected).sum())
    p = chi_square_sf(stat, B - 1) if B > 1 else 1.0
    return ChiSquareResult(stat, B - 1, p, tuple(int(c) for c in counts))


def _binomial_cdf_table(n: int, probs: Tensor) -> Tensor:
    """``[K, n + 1]`` CDF ``P(X <= c)`` of ``Binomial(n, p_k)`` for each ``p_k`` in ``probs [K]``."""
    c = torch.arange(n + 1, dtype=torch.float64)
    p = probs.to(torch.float64)[:, None]
    log_choose = torch.lgamma(torch.tensor(n + 1.0, dtype=torch.float64)) - torch.lgamma(c + 1) - torch.lgamma(n - c + 1)
    log_pmf = log_choose + c * torch.log(p) + (n - c) * torch.log1p(-p)
    return torch.cumsum(torch.exp(log_pmf), dim=1).clamp(max=1.0)


def _pointwise_p(counts: Tensor, cdf: Tensor) -> Tensor:
    """Two-sided binomial p-values ``[..., K]`` of ECDF counts ``[..., K]``
    (``cdf [K, n + 1]`` from :func:`_binomial_cdf_table`)."""
    K = cdf.shape[0]
    rows = torch.arange(K).expand_as(counts)
    below = cdf[rows, counts]  # P(X <= c)
    above = 1.0 - torch.where(counts > 0, cdf[rows, (counts - 1).clamp(min=0)], torch.zeros_like(below))  # P(X >= c)
    return torch.minimum(2 * torch.minimum(below, above), torch.ones_like(below))


@dataclass(frozen=True)
class EcdfTest:
    """The ECDF-difference test and its simultaneous band.

    ``z [K]`` are the evaluation points (fractional ranks ``k / (L + 1)``);
    ``ecdf_diff [K]`` is the observed ECDF minus ``z``; ``lower``/``upper``
    ``[K]`` the simultaneous ``1 - alpha`` band of that difference.
    """

    z: tuple[float, ...]
    ecdf_diff: tuple[float, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    alpha: float
    gamma: float
    """The pointwise level that gives the simultaneous ``1 - alpha``."""
    p_value: float
    inside: bool
    """Every point of the observed ECDF difference lies in the band."""


def ecdf_test(ranks: Tensor, num_draws: int, *, alpha: float = 0.05, num_points: int | None = None,
              simulations: int = 2000, seed: int = 0) -> EcdfTest:
    """Simultaneous ECDF band test of uniform ranks (Saeilynoja et al. 2022), by simulation.

    The ECDF of the ranks is evaluated at ``K`` equally spaced edges
    ``z_k = k / K`` of the rank scale (``K`` divides ``L + 1``; ranks below
    edge ``k`` are those with ``r < k (L + 1) / K``). Under uniformity the
    count below ``z_k`` is ``Binomial(N, z_k)``. ``simulations`` sets of ``N``
    uniform ranks give the null distribution of the smallest pointwise
    two-sided binomial p-value; ``gamma`` is its ``alpha`` quantile.

    Args:
        ranks: ``[N]`` ranks in ``{0, ..., L}``.
        num_draws: ``L``.
        alpha: the band's simultaneous level is ``1 - alpha``.
        num_points: ``K``; default the largest divisor of ``L + 1`` not above
            ``min(N, 100)``.
        simulations: uniform rank sets drawn for the null distribution.
        seed: seed of those draws (same seed, same band).
    """
    k, L = _check_ranks(ranks, num_draws)
    alpha = check_float("alpha", alpha, low=0.0, high=1.0, low_open=True, high_open=True)
    S = check_int("simulations", simulations, minimum=10)
    N = k.numel()
    if num_points is None:
        K = max(d for d in range(1, min(N, 100, L + 1) + 1) if (L + 1) % d == 0)
    else:
        K = check_int("num_points", num_points, minimum=1)
        if (L + 1) % K:
            raise ValueError(f"num_points: got {K}, expected a divisor of num_draws + 1 = {L + 1}")
    edges = torch.arange(1, K, dtype=torch.float64) / K  # interior edges; z = 0 and 1 carry no information
    if edges.numel() == 0:
        return EcdfTest((), (), (), (), alpha, 1.0, 1.0, True)
    cdf = _binomial_cdf_table(N, edges)

    def below_counts(r: Tensor) -> Tensor:  # r [..., N] -> [..., K - 1] counts of ranks below each edge
        idx = r * K // (L + 1)
        hist = torch.zeros(*idx.shape[:-1], K, dtype=torch.long).scatter_add_(-1, idx, torch.ones_like(idx))
        return torch.cumsum(hist, -1)[..., :-1]

    gen = torch.Generator().manual_seed(check_seed("seed", seed))
    null = torch.randint(0, L + 1, (S, N), generator=gen)
    null_min = _pointwise_p(below_counts(null), cdf).min(-1).values
    obs_counts = below_counts(k)
    obs_min = float(_pointwise_p(obs_counts, cdf).min())
    gamma = float(torch.quantile(null_min, alpha))
    cdf_np = cdf
    # band of counts: the central 1 - gamma binomial interval at each edge
    lo_idx = (cdf_np < gamma / 2).sum(1)
    hi_idx = (cdf_np < 1 - gamma / 2).sum(1)
    lower = lo_idx.to(torch.float64) / N - edges
    upper = hi_idx.to(torch.float64) / N - edges
    diff = obs_counts.to(torch.float64) / N - edges
    p_value = float((null_min <= obs_min).double().mean())
    inside = bool(((diff >= lower - 1e-12) & (diff <= upper + 1e-12)).all())
    return EcdfTest(tuple(edges.tolist()), tuple(diff.tolist()), tuple(lower.tolist()), tuple(upper.tolist()),
                    alpha, gamma, p_value, inside)


def coverage_from_ranks(ranks: Tensor, num_draws: int, levels: tuple[float, ...] = COVERAGE_LEVELS) -> dict[str, float]:
    """Share of simulations whose truth lies in the central credible interval.

    With ``L`` draws the truth is inside the central ``q`` interval when its
    fractional rank ``(r + 1/2) / (L + 1)`` lies in ``[(1 - q) / 2, (1 + q) / 2)``
    (half-open, so that under uniform ranks this happens with probability
    exactly ``q`` whenever ``q (L + 1)`` is an integer: ``L = 99`` and the
    levels 0.5, 0.8, 0.9, 0.95).

    Returns:
        ``{"0.9": share, ...}`` keyed by the level as text.
    """
    k, L = _check_ranks(ranks, num_draws)
    u = (k.to(torch.float64) + 0.5) / (L + 1)
    out = {}
    for q in levels:
        q = check_float("levels", q, low=0.0, high=1.0, low_open=True, high_open=True)
        inside = (u >= (1 - q) / 2 - 1e-12) & (u < (1 + q) / 2 - 1e-12)
        out[f"{q:g}"] = float(inside.double().mean())
    return out


def mean_resultant_length(angles: Tensor) -> Tensor:
    """``|mean(exp(i angle))|`` over the first axis: 0 for a uniform direction, 1 for a point.

    Args:
        angles: ``[L, *B]`` radians.

    Returns:
        ``[*B]``.
    """
    a = torch.as_tensor(angles, dtype=torch.float64)
    return torch.hypot(torch.cos(a).mean(0), torch.sin(a).mean(0))


def binomial_band(num_ranks: int, bins: int, level: float = 0.99) -> tuple[int, int]:
    """Central ``level`` interval of one histogram bin's count ``Binomial(N, 1 / bins)``."""
    N = check_int("num_ranks", num_ranks, minimum=1)
    B = check_int("bins", bins, minimum=1)
    cdf = _binomial_cdf_table(N, torch.tensor([1.0 / B], dtype=torch.float64))[0]
    lo = int((cdf < (1 - level) / 2).sum())
    hi = int((cdf < (1 + level) / 2).sum())
    return lo, hi


__all__ = [
    "COVERAGE_LEVELS", "ChiSquareResult", "EcdfTest", "binomial_band", "chi_square_sf", "chi_square_test",
    "coverage_from_ranks", "default_bins", "ecdf_test", "mean_resultant_length",
]
