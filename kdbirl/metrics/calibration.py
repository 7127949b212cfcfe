"""Calibration and cost: interval coverage, SBC ranks, Wasserstein-1, seconds per effective sample."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from kdbirl.metrics._common import _probabilities
from kdbirl.posterior import Posterior
from kdbirl.validate import as_tensor, check_float, check_int

def coverage(true_reward: Tensor, lower: Tensor, upper: Tensor) -> float:
    """Share of states whose true reward lies in ``[lower, upper]`` (inclusive).

    Args:
        true_reward, lower, upper: ``[S]`` each.
    """
    r = as_tensor("true_reward", true_reward, dtype=torch.float64, ndim=1)
    lo = as_tensor("lower", lower, dtype=torch.float64, ndim=1)
    hi = as_tensor("upper", upper, dtype=torch.float64, ndim=1)
    if lo.shape != r.shape or hi.shape != r.shape:
        raise ValueError(
            f"lower, upper: got shapes {tuple(lo.shape)}, {tuple(hi.shape)}, expected {tuple(r.shape)} like true_reward"
        )
    return float(((lo <= r) & (r <= hi)).to(torch.float64).mean())


def posterior_coverage(posterior: Posterior, true_reward: Tensor, level: float = 0.9, *,
                       up_to_scale: bool = False) -> float | None:
    """Share of states whose true reward lies in the posterior's central ``level`` interval
    (``None`` for a point estimate, which has no interval: MaxEnt IRL).

    ``up_to_scale``: of the unit-norm reward vectors instead, ``R / |R|_2`` for the truth and for
    every sample (:meth:`~kdbirl.posterior.Posterior.credible_interval`), the question a likelihood
    that sees rewards only up to a positive scale can answer (KD-BIRL's under the cosine reward
    distance: there the posterior's scale along a direction is the prior's, so the plain intervals
    hold a truth at the prior box's corner, the paper's ``beta = [-1, 1]``, only where its state
    reward is near 0). ``None`` also for a zero true reward, which has no direction.
    """
    level = check_float("level", level, low=0.0, high=1.0, low_open=True, high_open=True)
    if posterior.point_estimate:
        return None
    if not up_to_scale:
        lo, hi = posterior.credible_interval(level)
        return coverage(true_reward, lo, hi)
    r = as_tensor("true_reward", true_reward, dtype=torch.float64, ndim=1)
    if r.shape[0] != posterior.num_states:
        raise ValueError(f"true_reward: got shape {tuple(r.shape)}, expected [{posterior.num_states}] (the posterior's states)")
    top = float(r.abs().max())
    if top == 0.0:
        return None
    unit = r / top  # over its largest entry first, so that a tiny or huge reward keeps its direction
    lo, hi = posterior.credible_interval(level, up_to_scale=True)
    return coverage(unit / unit.norm(), lo, hi)


def sbc_ranks(true_value: Tensor, samples: Tensor) -> Tensor:
    """Simulation-based calibration ranks: how many posterior samples fall below the truth.

    With the truth drawn from the prior and ``L`` posterior samples given the
    data it generated, a calibrated posterior gives ranks uniform on
    ``{0, ..., L}``. Ties count as not below (``samples < truth``), so a
    posterior with atoms (a grid) biases ranks down.

    Args:
        true_value: ``[*B]`` true values (a scalar, ``[d]``, or ``[M, d]`` for
            ``M`` replicates).
        samples: ``[L, *B]`` posterior samples of each.

    Returns:
        ``[*B]`` long ranks in ``{0, ..., L}``.
    """
    truth = as_tensor("true_value", true_value, dtype=torch.float64)
    draws = as_tensor("samples", samples, dtype=torch.float64)
    if draws.ndim != truth.ndim + 1 or draws.shape[1:] != truth.shape or draws.shape[0] == 0:
        raise ValueError(f"samples: got shape {tuple(draws.shape)}, expected [L >= 1, {', '.join(map(str, truth.shape))}]")
    return (draws < truth).sum(0)


def sbc_histogram(ranks: Tensor, num_samples: int, bins: int | None = None) -> Tensor:
    """Counts of SBC ranks in ``bins`` equal bins of ``{0, ..., num_samples}``.

    Rank ``k`` falls in bin ``floor(k * bins / (num_samples + 1))``; with
    ``bins`` dividing ``num_samples + 1`` every bin covers the same number of
    ranks, so a calibrated posterior gives flat expected counts.

    Args:
        ranks: ranks of any shape (flattened), from :func:`sbc_ranks`.
        num_samples: ``L``, the posterior samples per rank.
        bins: number of bins; ``L + 1`` (one per rank) when omitted.

    Returns:
        ``[bins]`` long counts.
    """
    L = check_int("num_samples", num_samples, minimum=1)
    bins = L + 1 if bins is None else check_int("bins", bins, minimum=1)
    k = torch.as_tensor(ranks).reshape(-1).long()
    if ((k < 0) | (k > L)).any():
        raise ValueError(f"ranks: expected integers in [0, {L}]")
    return torch.bincount(k * bins // (L + 1), minlength=bins)


def _wasserstein1_columns(x: Tensor, y: Tensor, wx: Tensor, wy: Tensor) -> Tensor:
    """``[d]`` exact ``int |F_x - F_y|`` of two weighted empirical distributions per column of
    ``x [N, d]`` and ``y [M, d]`` (all columns in one sort: a loop over ICU-Sepsis' 716 states
    cost 0.2 s a posterior)."""
    both = torch.cat([x, y]).T.contiguous().numpy()  # [d, N + M]: contiguous rows sort fastest
    order = np.argsort(both, axis=1)  # (NumPy's SIMD sort: 1.7x torch.sort's speed here)
    values = torch.from_numpy(np.take_along_axis(both, order, 1))
    signed = torch.cat([wx, -wy])  # F_x - F_y jumps by +wx at an x sample and by -wy at a y sample
    cdf_gap = torch.cumsum(signed[torch.from_numpy(order)], 1)[:, :-1]
    return (cdf_gap.abs() * torch.diff(values, dim=1)).sum(1)


def wasserstein1(
    samples_a: Tensor,
    samples_b: Tensor,
    weights_a: Tensor | None = None,
    weights_b: Tensor | None = None,
) -> float:
    """Wasserstein-1 distance between two (weighted) sample sets.

    For 1-D samples this is exact: the integral of ``|F_a - F_b|`` between the
    weighted empirical CDFs. For ``d``-dimensional samples it is the MARGINAL
    version, the mean over coordinates of the exact 1-D distance between the
    marginals. It ignores dependence between coordinates and is not the joint
    optimal-transport distance: each marginal distance is at most the joint
    (Euclidean) W1, so the mean is a lower bound on it. No exact joint version
    is offered (it needs a transport solver the project does not depend on).

    Args:
        samples_a: ``[N]`` or ``[N, d]``.
        samples_b: ``[M]`` or ``[M, d]`` (same ``d``).
        weights_a, weights_b: ``[N]`` / ``[M]`` non-negative weights
            (normalised here), or ``None`` for equal weights.

    Returns:
        The distance (same units as the samples).
    """
    a = as_tensor("samples_a", samples_a, dtype=torch.float64)
    b = as_tensor("samples_b", samples_b, dtype=torch.float64)
    a = a[:, None] if a.ndim == 1 else a
    b = b[:, None] if b.ndim == 1 else b
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or a.shape[0] == 0 or b.shape[0] == 0:
        raise ValueError(
            f"samples_b: got shapes {tuple(a.shape)} and {tuple(b.shape)}, expected [N >= 1, d] and [M >= 1, d]"
        )
    N, M = a.shape[0], b.shape[0]
    wa = torch.full((N,), 1.0 / N, dtype=torch.float64) if weights_a is None else _probabilities("weights_a", weights_a, N)
    wb = torch.full((M,), 1.0 / M, dtype=torch.float64) if weights_b is None else _probabilities("weights_b", weights_b, M)
    return float(_wasserstein1_columns(a, b, wa, wb).mean())


def posterior_wasserstein1(a: Posterior, b: Posterior) -> float:
    """:func:`wasserstein1` between two posteriors' reward samples, mean over states.

    Zero-weight samples are dropped (they change no CDF) and the states are
    taken a block at a time, so a lazy posterior's ``[N, S]`` rewards are
    never formed whole.
    """
    if a.num_states != b.num_states:
        raise ValueError(f"b: has {b.num_states} states, expected {a.num_states} like a")
    wa, wb = a.sample_weights, b.sample_weights
    ka, kb = torch.nonzero(wa > 0).squeeze(-1), torch.nonzero(wb > 0).squeeze(-1)
    total = 0.0
    for states in a.state_blocks(ka.shape[0] + kb.shape[0]):
        width = states.stop - states.start
        # (the posteriors' rewards and weights are checked at construction: straight to the distance)
        gaps = _wasserstein1_columns(a.reward_columns(states, ka).to(torch.float64),
                                     b.reward_columns(states, kb).to(torch.float64),
                                     wa[ka] / wa[ka].sum(), wb[kb] / wb[kb].sum())
        total += width * float(gaps.mean())
    return total / a.num_states

