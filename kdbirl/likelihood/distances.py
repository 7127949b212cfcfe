"""Distances between encoded pairs and between rewards, and their prepared forms.

A metric is ``"euclidean"``, ``"cosine"`` or a callable distance
``(a [..., p, d], b [..., q, d]) -> [..., p, q]`` (not squared). The kernels of
:mod:`kdbirl.likelihood` need squared distances many times against the same
training points, so points are first *prepared* once (:func:`_prepare`:
Euclidean points centred, cosine points scaled to unit norm) and squared
distances are taken between prepared points (:func:`_prepared_squared_distance`).
"""
from __future__ import annotations

from typing import Any, Callable, Union

import torch
from torch import Tensor

Metric = Callable[[Tensor, Tensor], Tensor]
"""A distance ``(a [..., p, d], b [..., q, d]) -> [..., p, q]`` (not squared)."""
MetricLike = Union[str, Metric]

METRICS = ("euclidean", "cosine")
"""The built-in metric names."""
COSINE_NORM_EPS = 1e-12
"""Norms are clamped to at least this in the cosine distance (see :func:`cosine_distance`)."""
_DIRECT_MAX_ELEMENTS = 2**15  # below this many terms a broadcast beats the |a|^2 + |b|^2 - 2 a.b identity

def _unit(z: Tensor) -> Tensor:
    """Rows scaled to unit norm; a zero row stays zero (norm clamped to ``COSINE_NORM_EPS``)."""
    return z / torch.linalg.vector_norm(z, dim=-1, keepdim=True).clamp_min(COSINE_NORM_EPS)


def cosine_distance(a: Tensor, b: Tensor) -> Tensor:
    """Cosine distance ``1 - cos(a, b)``, ``[..., p, d] x [..., q, d] -> [..., p, q]``.

    Defined everywhere: the norms are clamped to at least ``COSINE_NORM_EPS``
    (1e-12), so the cosine with a zero vector is taken as 0 (distance 1) and
    gradients stay finite (though of order ``1 / COSINE_NORM_EPS`` at zero,
    where the cosine has no continuous extension).
    """
    return 1.0 - _unit(a) @ _unit(b).mT


def euclidean_distance(a: Tensor, b: Tensor) -> Tensor:
    """Euclidean distance, ``[..., p, d] x [..., q, d] -> [..., p, q]``."""
    return _prepared_squared_distance("euclidean", a, b).sqrt()


def _resolve_metric(name: str, metric: Any) -> MetricLike:
    if callable(metric) or (isinstance(metric, str) and metric in METRICS):
        return metric
    raise ValueError(
        f"{name}: got {metric!r}, expected one of {METRICS} or a callable "
        "(a [..., p, d], b [..., q, d]) -> [..., p, q] distances"
    )


def _prepare(metric: MetricLike, z: Tensor, center: Tensor | None) -> Tensor:
    """Put points in the form :func:`_prepared_squared_distance` takes.

    Euclidean points are centred (fewer cancellation errors in the
    ``|a|^2 + |b|^2 - 2 a.b`` identity), cosine points scaled to unit norm.
    """
    if metric == "euclidean":
        return z - center if center is not None else z
    if metric == "cosine":
        return _unit(z)
    return z


def _prepared_squared_distance(metric: MetricLike, a: Tensor, b: Tensor) -> Tensor:
    """Squared distances ``[p, q]`` between prepared points ``a [p, d]``, ``b [q, d]``."""
    if metric == "euclidean":
        p, q, d = a.shape[-2], b.shape[-2], a.shape[-1]
        if p * q * d <= _DIRECT_MAX_ELEMENTS:
            return (a[..., :, None, :] - b[..., None, :, :]).square().sum(-1)
        sq = a.square().sum(-1)[..., :, None] + b.square().sum(-1)[..., None, :] - 2.0 * (a @ b.mT)
        return sq.clamp_min(0.0)
    if metric == "cosine":
        return (1.0 - a @ b.mT).square()
    dist = metric(a, b)
    expected = (*a.shape[:-1], b.shape[-2])
    if not isinstance(dist, Tensor) or tuple(dist.shape) != expected:
        got = tuple(dist.shape) if isinstance(dist, Tensor) else type(dist).__name__
        raise ValueError(f"metric: a callable metric returned {got}, expected a tensor of shape {expected}")
    return dist.square()


def _metric_name(metric: MetricLike) -> str:
    return metric if isinstance(metric, str) else "callable"

