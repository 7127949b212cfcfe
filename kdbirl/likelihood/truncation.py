"""A second round of training rewards in a truncated prior region (issue 27, item 3).

KD-BIRL's CKDE is a Nadaraya-Watson average over the training rewards near ``R``; with ``K``
rewards spread over the whole prior, few lie where the expert's posterior is, and the average
there is taken over a reward kernel wider than the posterior. The second round spends ``K_2``
more rewards where the first round's posterior holds its mass, after Deistler, Goncalves and
Macke (2022, "Truncated proposals for scalable and hassle-free simulation-based inference"):

- the region is the first posterior's highest-density set that holds ``mass`` of it,
  ``{theta : log p_1(theta) >= t}`` with ``p_1 = prior x tempered CKDE`` and ``t`` the threshold
  at which the first posterior's points hold ``mass`` (:func:`hpd_threshold`), intersected with
  the prior's support (``log p_1 = -inf`` outside it). A density threshold rather than a
  bounding box because the linear family's posterior is a wedge from the origin (the cosine
  distance ignores scale), whose bounding box holds most of the prior;
- the ``K_2`` rewards are prior draws that fall in it (rejection, :func:`truncated_prior_draws`),
  i.e. draws from the prior restricted to the region, as TSNPE draws them;
- the reward kernel may narrow so that a reward in the region has as many training rewards
  within one kernel as a first-round reward had (:func:`neighbour_bandwidth`): the sizing
  rule's neighbour count (:func:`kdbirl.pipeline.training_set_size`) kept on the denser design,
  which with the first round's pairs per reward also keeps its state matches per state.

:class:`kdbirl.pipeline.KDBIRL` (``rounds: 2``) builds the agents, the union's CKDE, its
calibration and posterior; this module holds the three rules, each testable alone.
"""
from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

from kdbirl.likelihood.distances import cosine_distance, euclidean_distance
from kdbirl.validate import check_float, check_int

MAX_PROPOSALS = 2**21
"""Most prior draws :func:`truncated_prior_draws` tries (a region holding under about
``K_2 / 2^21`` of the prior is refused rather than sampled for minutes)."""
_NEIGHBOUR_ROWS = 1024  # rewards whose neighbour counts are averaged (all of them up to this many)


def hpd_threshold(log_density: Tensor, weights: Tensor | None, mass: float) -> float:
    """The largest ``t`` such that the points with ``log_density >= t`` hold at least ``mass``.

    Args:
        log_density: ``[N]`` the (unnormalised) log posterior density at the posterior's points.
        weights: ``[N]`` their weights (a grid posterior's probabilities), or ``None`` for
            equally weighted samples (SMC, MCMC).
        mass: the share of the posterior the region must hold, in ``(0, 1)``.

    Returns:
        The threshold (``-inf`` when the points of finite density hold less than ``mass``).
    """
    mass = check_float("truncation_mass", mass, low=0.0, high=1.0, low_open=True, high_open=True)
    ld = torch.as_tensor(log_density, dtype=torch.float64).reshape(-1)
    if ld.numel() == 0:
        raise ValueError("log_density: got no points, expected the posterior's points")
    w = torch.ones_like(ld) if weights is None else torch.as_tensor(weights, dtype=torch.float64).reshape(-1)
    if w.shape != ld.shape or not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) <= 0:
        raise ValueError(f"weights: got shape {tuple(w.shape)}, expected {tuple(ld.shape)} finite non-negative "
                         "weights with a positive sum")
    w = torch.where(torch.isfinite(ld), w, torch.zeros_like(w))  # -inf: outside the prior's support
    order = torch.argsort(ld, descending=True)
    cum = torch.cumsum(w[order], 0) / w.sum()
    k = int(torch.searchsorted(cum, torch.tensor(mass, dtype=torch.float64)))
    if k >= order.numel():
        return -math.inf
    return float(ld[order[k]])


def truncated_prior_draws(log_density: Callable[[Tensor], Tensor], propose: Callable[[int], Tensor], count: int,
                          threshold: float, *, batch: int = 4096,
                          max_proposals: int = MAX_PROPOSALS) -> tuple[Tensor, float]:
    """``count`` prior draws inside ``{theta : log_density(theta) >= threshold}``, by rejection.

    Args:
        log_density: ``theta [B, d] -> [B]``, the first posterior's log density (``-inf`` off the prior).
        propose: ``B -> [B, d]`` prior draws (seeded by the caller: the same stream, the same draws).
        count: ``K_2``.
        threshold: from :func:`hpd_threshold`.
        batch: proposals per evaluation.
        max_proposals: the most proposals tried.

    Returns:
        ``(draws [count, d], share)``: the first ``count`` accepted draws in proposal order, and
        the share of all proposals accepted (an estimate of the region's prior mass).

    Raises:
        ValueError: ``truncation_mass`` names the setting when the region is too small to fill
            within ``max_proposals``.
    """
    count = check_int("second_round_rewards", count, minimum=1)

    def inside(theta: Tensor) -> Tensor:
        with torch.no_grad():
            return log_density(theta) >= threshold

    draws, have, proposed = draws_inside(inside, propose, count, batch=batch, max_proposals=max_proposals)
    if draws is None:
        raise ValueError(f"truncation_mass: got a region holding about {have / max(proposed, 1):.2e} of the "
                         f"prior ({have} of {proposed} prior draws), expected one that {count} draws can fill "
                         f"within {max_proposals} proposals (raise truncation_mass)")
    return draws, have / proposed


def draws_inside(inside: Callable[[Tensor], Tensor], propose: Callable[[int], Tensor], count: int, *,
                 batch: int = 4096, max_proposals: int = MAX_PROPOSALS) -> tuple[Tensor | None, int, int]:
    """Rejection from ``propose`` into the set ``inside`` (``theta [B, d] -> bool [B]``), batch by batch.

    Returns:
        ``(draws [count, d], accepted, proposed)``: the first ``count`` accepted draws in proposal
        order, and how many of how many proposals were accepted; ``draws`` is ``None`` when
        ``max_proposals`` did not fill it (the caller names its own setting).
    """
    batch = check_int("batch", batch, minimum=1)
    kept: list[Tensor] = []
    have = proposed = 0
    while have < count:
        if proposed >= max_proposals:
            return None, have, proposed
        theta = propose(batch)
        proposed += theta.shape[0]
        mask = inside(theta)
        kept.append(theta[mask])
        have += int(mask.sum())
    return torch.cat(kept)[:count], have, proposed


def _kernel_sq_distances(rows: Tensor, columns: Tensor, metric: str) -> Tensor:
    dist = cosine_distance if metric == "cosine" else euclidean_distance
    return dist(rows[None], columns[None])[0].pow(2)


def mean_neighbours(rows: Tensor, columns: Tensor, bandwidth: float, metric: str, *,
                    same: bool = False) -> float:
    """The mean over ``rows`` of ``sum_j exp(-d_r(row, column_j)^2 / (2 h'))``: how many training
    rewards fall within one reward kernel of a reward (``same``: ``rows`` are the first columns,
    and each row's own kernel value, 1, is left out)."""
    rows = rows[:_NEIGHBOUR_ROWS]
    k = torch.exp(-_kernel_sq_distances(rows, columns, metric) / (2.0 * bandwidth))
    total = k.sum(1)
    if same:
        total = total - 1.0
    return float(total.mean())


def neighbour_bandwidth(first: Tensor, second: Tensor, bandwidth: float, metric: str) -> float:
    """``h'`` for the union of two rounds: the first round's neighbour count kept on the denser design.

    The first round's rewards ``first [K_1, d]`` had on average ``N_1`` others within one kernel
    of width ``bandwidth`` (:func:`mean_neighbours`); a second-round reward (``second [K_2, d]``)
    has more at that width, since the region is denser. The returned ``h' <= bandwidth`` is the
    one at which a second-round reward has ``N_1`` union rewards within one kernel (found by
    bisection in ``log h'``; the count rises with ``h'``), so the average over training rewards
    is taken over a narrower kernel with as many rewards behind it as in the first round.
    """
    bandwidth = check_float("reward_bandwidth", bandwidth, low=0.0, low_open=True)
    first, second = first.to(torch.float64), second.to(torch.float64)
    union = torch.cat([second, first])  # the second round's rows first: `same` leaves each row's own term out
    target = mean_neighbours(first, first, bandwidth, metric, same=True)
    rows = second[:_NEIGHBOUR_ROWS]
    sq = _kernel_sq_distances(rows, union, metric)

    def neighbours(h: float) -> float:
        return float(torch.exp(-sq / (2.0 * h)).sum(1).sub(1.0).mean())

    if neighbours(bandwidth) <= target:
        return bandwidth
    lo, hi = math.log(bandwidth) - 40.0, math.log(bandwidth)  # neighbours(exp(lo)) is about 0 <= target
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if neighbours(math.exp(mid)) > target:
            hi = mid
        else:
            lo = mid
    return math.exp(hi)


__all__ = ["MAX_PROPOSALS", "draws_inside", "hpd_threshold", "mean_neighbours", "neighbour_bandwidth", "truncated_prior_draws"]
