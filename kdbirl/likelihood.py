"""The conditional kernel density (CKDE) likelihood of KD-BIRL (METHODS.md section 4).

With Gaussian kernels in the paper's variance convention (``h`` and ``h'``
play the role of variances), for expert pairs ``x_i`` (``i = 1..n``) and
training pairs ``(x_j, R_j)`` (``j = 1..m``)::

    log w_j(R)     = -d_r(R, R_j)^2 / (2 h') - logsumexp_l(-d_r(R, R_l)^2 / (2 h'))
    log p(x_i | R) = logsumexp_j(-d_s(x_i, x_j)^2 / (2 h) + log w_j(R))
    log L(R)       = sum_i log p(x_i | R)                          (paper eq. 3)

No other constant is added (no Gaussian normalisers), so two correct
implementations agree to rounding error.

How it is computed. Training pairs are merged: ``U`` unique training inputs,
``K`` distinct training rewards, and ``P`` unique (input, reward)
combinations with counts ``c_uk``; identical expert pairs are merged too
(``n_u`` unique, with counts). Grouping the sum over ``j`` by reward::

    log p(x_i | R) = logsumexp_k(G_ik + lk_k(R)) - logsumexp_k(log n_k + lk_k(R))
    G_ik           = logsumexp_{u in reward k}(-d_s(x_i, x_u)^2 / (2 h) + log c_uk)
    lk_k(R)        = -d_r(R, R_k)^2 / (2 h'),   n_k = number of pairs of reward k

``G`` (``[n_u, K]``) does not depend on the reward: :meth:`CKDELikelihood.set_expert`
computes it once per expert set, in float64, and caches it with one extra row
``log n_k`` so that the normaliser comes out of the same reduction. A call for
``B`` rewards then costs one ``B x K`` reward-kernel matrix and one log-space
``(n_u + 1) x K`` by ``K x B`` reduction; since ``K <= P <= m`` this is never
more work than the ``n x m`` by ``m x B`` product of the unmerged formula, and
no ``B x n x m`` tensor is ever formed.

The log-space reduction is a matrix product of ``exp(G - max_k G + s)``
(shifted per expert row, cached) with ``exp(lk - max_k lk + s)`` (shifted per
reward), the shifts added back after the log, so an expert pair far from every
training pair stays finite. The scale ``s`` and a floor keep every nonzero
product a normal float (see :func:`_scales`); entries whose scaled sum is too
small to be accurate to about ``eps`` (both shifts large at once) are
recomputed exactly as logsumexps, so the result is accurate in log space in
every case. One reward per call (NUTS) on CPU buffers takes a fast path
(:meth:`CKDELikelihood._single_reward`): the same arithmetic in NumPy with a
hand-written gradient, falling back to the general path where it does not
apply. With the cosine distance and ``2 / h'`` inside the float range
(true at the paper's ``h' = 0.03``), ``lk`` needs no per-reward shift at all.

Memory: the temporaries of one call are bounded by ``memory_budget_bytes``
(default 256 MiB; chunks are also capped at 64 MiB, beyond which they gain
nothing) by chunking over rewards and, when one reward against all ``K``
training rewards would not fit, over training rewards too (partial results
combined with ``logaddexp``). The cache holds ``2 (n_u + 1) K`` values. When
gradients are recorded, each chunk's saved intermediates (about
``B_chunk x (K_chunk + n_u)`` values) live until ``backward``.

Devices: the training data are merged on the CPU; move the module with
``.to(device)`` (and ``.to(dtype)``) like any other.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn

from kdbirl import io
from kdbirl.validate import as_tensor, check_float, check_int, check_seed

Metric = Callable[[Tensor, Tensor], Tensor]
"""A distance ``(a [..., p, d], b [..., q, d]) -> [..., p, q]`` (not squared)."""
MetricLike = Union[str, Metric]

DEFAULT_BANDWIDTH = 0.03
"""The paper's ``h = h' = 0.03`` (variance convention): the default of both bandwidths."""
DEFAULT_MEMORY_BUDGET_BYTES = 256 * 2**20
"""Bound on one call's temporaries (256 MiB)."""
DEFAULT_CV_GRID = (0.01, 0.03, 0.1, 0.3, 1.0)
"""Candidate bandwidths of :func:`select_bandwidths_cv` when none are given."""
BANDWIDTH_RULES = ("silverman", "scott")
METRICS = ("euclidean", "cosine")
FORMAT_KIND = "ckde_likelihood"
FORMAT_VERSION = 1

COSINE_NORM_EPS = 1e-12
"""Norms are clamped to at least this in the cosine distance (see :func:`cosine_distance`)."""
_DATA_BUFFERS = ("train_unique_inputs", "training_rewards", "pair_input_index", "pair_reward_index", "pair_counts")
_EXPERT_BUFFERS = ("expert_inputs", "expert_inverse", "expert_weights", "expert_log_kernel")
_RULE_SAMPLE_SIZE = 2048
_CHUNK_CAP_BYTES = 64 * 2**20  # bigger chunks gain nothing and each allocation costs fresh pages
_DIRECT_MAX_ELEMENTS = 2**15  # below this many terms a broadcast logsumexp beats a product


# ----------------------------------------------------------------------------- distances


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


# ----------------------------------------------------------------------------- merged data


@dataclass(frozen=True)
class MergedPairs:
    """Training pairs merged by input and by reward, with counts.

    Built by :func:`merge_training_pairs` (on the CPU); every reward and every
    input occurs in at least one combination.
    """

    unique_inputs: Tensor
    """``[U, d_x]`` the distinct training inputs."""
    rewards: Tensor
    """``[K, d_r]`` the distinct training rewards."""
    pair_input_index: Tensor
    """``[P]`` long, input of each distinct (input, reward) combination."""
    pair_reward_index: Tensor
    """``[P]`` long, reward of each combination."""
    pair_counts: Tensor
    """``[P]`` long, number of training pairs in each combination (>= 1)."""

    @property
    def n_pairs(self) -> int:
        """``m``, the number of training pairs."""
        return int(self.pair_counts.sum())

    def input_counts(self) -> Tensor:
        """``[U]`` long, number of training pairs with each input."""
        return torch.zeros(self.unique_inputs.shape[0], dtype=torch.long).index_add_(
            0, self.pair_input_index, self.pair_counts)

    def reward_counts(self) -> Tensor:
        """``[K]`` long, ``n_k``: number of training pairs of each reward."""
        return torch.zeros(self.rewards.shape[0], dtype=torch.long).index_add_(
            0, self.pair_reward_index, self.pair_counts)

    def subset(self, keep: Tensor) -> MergedPairs:
        """The combinations where ``keep [P]`` is true, with unused inputs and rewards dropped."""
        pin, pk = self.pair_input_index[keep], self.pair_reward_index[keep]
        used_in, new_in = torch.unique(pin, return_inverse=True)
        used_k, new_k = torch.unique(pk, return_inverse=True)
        return MergedPairs(self.unique_inputs[used_in], self.rewards[used_k], new_in, new_k, self.pair_counts[keep])


def _check_matrix(name: str, value: Any, *, width: int | None = None, width_of: str = "") -> Tensor:
    t = as_tensor(name, value, ndim=2)
    if not t.is_floating_point():
        t = t.to(torch.float64)
    if t.shape[0] == 0:
        raise ValueError(f"{name}: got an empty set (shape {tuple(t.shape)}), expected at least one row")
    if width is not None and t.shape[1] != width:
        raise ValueError(f"{name}: got width {t.shape[1]} (shape {tuple(t.shape)}), expected {width}{width_of}")
    return t


def merge_training_pairs(train_inputs: Any, reward_params: Any, reward_index: Any) -> MergedPairs:
    """Merge training pairs by input and by reward.

    Args:
        train_inputs: ``[m, d_x]`` encoded training pairs.
        reward_params: ``[K0, d_r]`` reward parameters (duplicate rows and
            rewards without pairs are allowed; they are merged or dropped).
        reward_index: ``[m]`` integer, the reward of each pair.

    Returns:
        The :class:`MergedPairs` (float64 inputs and rewards).
    """
    inputs = _check_matrix("train_inputs", train_inputs).detach().cpu().to(torch.float64)
    params = _check_matrix("reward_params", reward_params).detach().cpu().to(torch.float64)
    index = torch.as_tensor(reward_index).cpu()
    m = inputs.shape[0]
    if index.ndim != 1 or index.shape[0] != m or index.is_floating_point() or index.dtype == torch.bool:
        raise ValueError(
            f"reward_index: got shape {tuple(index.shape)} and dtype {index.dtype}, expected [{m}] integers "
            "(one per row of train_inputs)"
        )
    index = index.long()
    if index.min() < 0 or index.max() >= params.shape[0]:
        raise ValueError(
            f"reward_index: got values in [{int(index.min())}, {int(index.max())}], expected [0, {params.shape[0]})"
        )
    unique_inputs, input_of_pair = torch.unique(inputs, dim=0, return_inverse=True)
    unique_params, param_to_unique = torch.unique(params, dim=0, return_inverse=True)
    used, reward_of_pair = torch.unique(param_to_unique[index], return_inverse=True)
    rewards = unique_params[used]
    combos, counts = torch.unique(torch.stack([input_of_pair, reward_of_pair], 1), dim=0, return_counts=True)
    return MergedPairs(unique_inputs, rewards, combos[:, 0].contiguous(), combos[:, 1].contiguous(), counts)


def _merge_pair_rewards(train_inputs: Any, train_rewards: Any) -> MergedPairs:
    """:func:`merge_training_pairs` for one reward row per pair (``[m, d_x]``, ``[m, d_r]``)."""
    inputs = _check_matrix("train_inputs", train_inputs)
    rewards = _check_matrix("train_rewards", train_rewards)
    if rewards.shape[0] != inputs.shape[0]:
        raise ValueError(
            f"train_rewards: got {rewards.shape[0]} rows, expected {inputs.shape[0]} (one per row of train_inputs)"
        )
    return merge_training_pairs(inputs, rewards, torch.arange(rewards.shape[0]))


# ----------------------------------------------------------------------------- bandwidths


def _check_bandwidth(name: str, value: Any) -> float | str:
    if isinstance(value, str):
        if value in BANDWIDTH_RULES:
            return value
        raise ValueError(f"{name}: got {value!r}, expected a positive number or one of {BANDWIDTH_RULES}")
    return check_float(name, value, low=0.0, low_open=True)


def _mean_squared_pair_distance(points: Tensor, counts: Tensor, metric: MetricLike, seed: int) -> float:
    """Mean of ``d(z_j, z_l)^2`` over ordered pairs ``j != l`` of the sample with multiplicities."""
    n = float(counts.sum())
    if metric == "euclidean":  # closed form: sum_{j != l} |z_j - z_l|^2 = 2 n sum_j |z_j - mean|^2
        w = counts.to(points.dtype)
        mean = (w[:, None] * points).sum(0) / n
        return float(2.0 * (w * (points - mean).square().sum(1)).sum() / (n - 1.0))
    if points.shape[0] > _RULE_SAMPLE_SIZE:
        gen = torch.Generator().manual_seed(seed)
        draws = torch.multinomial(counts.to(torch.float64), _RULE_SAMPLE_SIZE, replacement=True, generator=gen)
        points, counts, n = points[draws], torch.ones(_RULE_SAMPLE_SIZE, dtype=torch.long), float(_RULE_SAMPLE_SIZE)
    z = _prepare(metric, points, None)
    d2 = _prepared_squared_distance(metric, z, z).fill_diagonal_(0.0)
    w = counts.to(points.dtype)
    return float(w @ d2 @ w / (n * (n - 1.0)))


def rule_of_thumb_bandwidth(
    points: Tensor,
    rule: str = "silverman",
    *,
    metric: MetricLike = "euclidean",
    counts: Tensor | None = None,
    seed: int = 0,
) -> float:
    """A rule-of-thumb bandwidth in the variance convention, computed on the distances.

    With ``d`` the width of the points and ``N`` the sample size (the sum of
    ``counts``), the spread is ``sigma^2 = mean_{j != l} d(z_j, z_l)^2 / (2 d)``
    over ordered pairs of distinct sample members; for the Euclidean metric
    this is exactly the mean per-coordinate (unbiased) variance, computed in
    closed form. For other metrics it is computed over all pairs, or, beyond
    2048 distinct points, over 2048 draws (with replacement, proportional to
    ``counts``, seeded by ``seed``). Then, squaring the normal-reference rules
    for a standard deviation::

        silverman: h = sigma^2 * (4 / ((d + 2) N)) ** (2 / (d + 4))
        scott:     h = sigma^2 * N ** (-2 / (d + 4))

    Args:
        points: ``[N_distinct, d]`` the distinct points.
        rule: ``"silverman"`` or ``"scott"``.
        metric: ``"euclidean"``, ``"cosine"`` or a callable distance.
        counts: ``[N_distinct]`` multiplicities (default: all 1).
        seed: seed of the subsample (non-Euclidean metrics only).

    Returns:
        The bandwidth ``h > 0``.
    """
    points = _check_matrix("points", points).to(torch.float64)
    metric = _resolve_metric("metric", metric)
    if rule not in BANDWIDTH_RULES:
        raise ValueError(f"rule: got {rule!r}, expected one of {BANDWIDTH_RULES}")
    counts = torch.ones(points.shape[0], dtype=torch.long) if counts is None else torch.as_tensor(counts)
    if counts.shape != (points.shape[0],) or counts.is_floating_point() or bool((counts < 1).any()):
        raise ValueError(
            f"counts: got shape {tuple(counts.shape)} and dtype {counts.dtype}, expected [{points.shape[0]}] "
            "integers >= 1 (one per row of points)"
        )
    counts = counts.long()
    n, d = int(counts.sum()), points.shape[1]
    if n < 2:
        raise ValueError(f"points: got a sample of size {n}, expected at least 2 for a rule-of-thumb bandwidth")
    sigma2 = _mean_squared_pair_distance(points, counts, metric, check_seed("seed", seed)) / (2.0 * d)
    if not sigma2 > 0.0:
        raise ValueError(f"points: all {n} points are at distance 0, a rule-of-thumb bandwidth needs a spread")
    if rule == "silverman":
        return sigma2 * (4.0 / ((d + 2.0) * n)) ** (2.0 / (d + 4.0))
    return sigma2 * n ** (-2.0 / (d + 4.0))


# ----------------------------------------------------------------------------- the module


class CKDELikelihood(nn.Module):
    """The KD-BIRL log-likelihood ``log L(R) = sum_i log p_hat(x_i | R)`` as a module.

    Args:
        train_inputs: ``[m, d_x]`` encoded training pairs ``x_j``.
        train_rewards: ``[m, d_r]`` parameters of the reward ``R_j`` behind
            each pair (pairs sharing a reward are merged by value).
        state_bandwidth: ``h`` (variance convention); a positive number, or
            ``"silverman"`` / ``"scott"`` (see :func:`rule_of_thumb_bandwidth`,
            computed on the ``m`` training inputs). Default 0.03 (the paper's).
        reward_bandwidth: ``h'``; a positive number or a rule name (computed
            on the ``K`` distinct training rewards). Default 0.03 (the paper's).
        state_metric: ``d_s``: ``"euclidean"`` (default), ``"cosine"``, or a
            callable distance ``(a [..., p, d], b [..., q, d]) -> [..., p, q]``.
        reward_metric: ``d_r``: ``"cosine"`` (default, the paper's choice for
            linear rewards), ``"euclidean"`` (nonparametric rewards) or a callable.
        memory_budget_bytes: bound on one call's temporaries (default 256 MiB).
        dtype: floating dtype of the buffers; default: that of the training
            tensors if floating, else float64. ``.to(dtype)`` changes it later.

    Buffers: ``train_unique_inputs [U, d_x]``, ``training_rewards [K, d_r]``,
    ``pair_input_index``, ``pair_reward_index``, ``pair_counts`` (``[P]``), and
    once :meth:`set_expert` has run, the expert cache ``expert_inputs [n, d_x]``,
    ``expert_inverse [n]``, ``expert_weights [n_u + 1]`` and
    ``expert_log_kernel [n_u + 1, K]`` (plus two derived, unsaved buffers of
    the same size). ``load_state_dict`` adopts the checkpoint's data and
    expert set (their shapes may differ). Hyperparameters (bandwidths,
    metrics) are not in ``state_dict()``; :meth:`save` / :meth:`load` keep
    everything.
    """

    # test hook: reductions with at most this many terms use a plain broadcast logsumexp
    _direct_max_elements = 0

    def __init__(
        self,
        train_inputs: Tensor,
        train_rewards: Tensor,
        *,
        state_bandwidth: float | str = DEFAULT_BANDWIDTH,
        reward_bandwidth: float | str = DEFAULT_BANDWIDTH,
        state_metric: MetricLike = "euclidean",
        reward_metric: MetricLike = "cosine",
        memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if dtype is None:
            dtype = _default_dtype(train_inputs, train_rewards)
        self._setup(
            _merge_pair_rewards(train_inputs, train_rewards),
            state_bandwidth=state_bandwidth, reward_bandwidth=reward_bandwidth,
            state_metric=state_metric, reward_metric=reward_metric,
            memory_budget_bytes=memory_budget_bytes, dtype=dtype,
        )

    # -- construction -------------------------------------------------------------

    def _setup(
        self,
        merged: MergedPairs,
        *,
        state_bandwidth: float | str = DEFAULT_BANDWIDTH,
        reward_bandwidth: float | str = DEFAULT_BANDWIDTH,
        state_metric: MetricLike = "euclidean",
        reward_metric: MetricLike = "cosine",
        memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES,
        dtype: torch.dtype = torch.float64,
        encoding: str | None = None,
    ) -> None:
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype: got {dtype!r}, expected a floating torch.dtype")
        self._state_metric = _resolve_metric("state_metric", state_metric)
        self._reward_metric = _resolve_metric("reward_metric", reward_metric)
        self.memory_budget_bytes = memory_budget_bytes
        self.encoding = encoding
        self._expert_source: tuple[Tensor, int] | None = None
        self._fast_cache: tuple | None = None
        self.register_buffer("train_unique_inputs", merged.unique_inputs.to(dtype))
        self.register_buffer("training_rewards", merged.rewards.to(dtype))
        self.register_buffer("pair_input_index", merged.pair_input_index)
        self.register_buffer("pair_reward_index", merged.pair_reward_index)
        self.register_buffer("pair_counts", merged.pair_counts)
        for name in _EXPERT_BUFFERS:
            self.register_buffer(name, None)
        # derived buffers (not saved): prepared training rewards, and the scaled expert kernel
        for name in ("_reward_center", "_prepared_rewards", "_reward_sq_norms", "_expert_row_offset",
                     "_expert_scaled_kernel_T"):
            self.register_buffer(name, None, persistent=False)
        self._derive_reward_buffers()
        self.register_load_state_dict_post_hook(_after_load_state_dict)
        self._state_bandwidth = self._resolve_bandwidth("state_bandwidth", state_bandwidth, merged)
        self._reward_bandwidth = self._resolve_bandwidth("reward_bandwidth", reward_bandwidth, merged)

    @torch.no_grad()
    def _derive_reward_buffers(self) -> None:
        rewards = self.training_rewards
        center = rewards.mean(0) if self._reward_metric == "euclidean" else None
        self._reward_center = center
        self._prepared_rewards = _prepare(self._reward_metric, rewards, center)
        self._reward_sq_norms = self._prepared_rewards.square().sum(1)

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args: Any, **kwargs: Any) -> None:
        # the data buffers' shapes depend on the data: take the checkpoint's (no expert set in it: none here)
        for name in _DATA_BUFFERS + _EXPERT_BUFFERS:
            value = state_dict.get(prefix + name)
            if value is None:
                if name in _EXPERT_BUFFERS:
                    self._buffers[name] = None
                continue
            current = self._buffers.get(name)
            if current is None or current.shape != value.shape:
                like = self.training_rewards if value.is_floating_point() else self.pair_counts
                self._buffers[name] = torch.empty(value.shape, dtype=like.dtype, device=like.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @classmethod
    def from_merged(cls, merged: MergedPairs, **kwargs: Any) -> CKDELikelihood:
        """Build from already merged training pairs (keyword arguments as the constructor)."""
        self = cls.__new__(cls)
        nn.Module.__init__(self)
        kwargs.setdefault("dtype", torch.float64)
        self._setup(merged, **kwargs)
        return self

    @classmethod
    def from_training_set(cls, training_set: Any, *, encoding: str = "coords_move", **kwargs: Any) -> CKDELikelihood:
        """Build from a :class:`kdbirl.demos.TrainingSet`, merging pairs by reward.

        Uses the ``K`` distinct ``training_set.reward_params`` with
        ``training_set.reward_index`` directly (no reward row per pair).

        Args:
            training_set: has ``pairs.states``, ``pairs.actions`` (``[m]``),
                ``reward_params [K, d_r]``, ``reward_index [m]`` and ``model``.
            encoding: pair encoding for :func:`kdbirl.demos.encode_pairs`;
                encode the expert pairs the same way.
            **kwargs: as the constructor (bandwidths, metrics, budget, dtype).
        """
        from kdbirl.demos import encode_pairs

        pairs = training_set.pairs
        inputs = encode_pairs(training_set.model, pairs.states, pairs.actions, encoding)
        merged = merge_training_pairs(inputs, training_set.reward_params, training_set.reward_index)
        return cls.from_merged(merged, encoding=encoding, **kwargs)

    def _resolve_bandwidth(self, name: str, value: Any, merged: MergedPairs | None = None) -> float:
        value = _check_bandwidth(name, value)
        if isinstance(value, float):
            return value
        merged = merged if merged is not None else self.merged_pairs()
        if name == "state_bandwidth":
            return rule_of_thumb_bandwidth(
                merged.unique_inputs, value, metric=self._state_metric, counts=merged.input_counts())
        return rule_of_thumb_bandwidth(merged.rewards, value, metric=self._reward_metric)

    def merged_pairs(self) -> MergedPairs:
        """The merged training pairs (float64, on the CPU)."""
        return MergedPairs(
            self.train_unique_inputs.detach().cpu().double(), self.training_rewards.detach().cpu().double(),
            self.pair_input_index.cpu(), self.pair_reward_index.cpu(), self.pair_counts.cpu())

    # -- properties ---------------------------------------------------------------

    @property
    def state_bandwidth(self) -> float:
        """``h`` (variance convention). Setting it recomputes the expert cache."""
        return self._state_bandwidth

    @state_bandwidth.setter
    def state_bandwidth(self, value: float | str) -> None:
        previous, self._state_bandwidth = self._state_bandwidth, self._resolve_bandwidth("state_bandwidth", value)
        if self.expert_inputs is not None and self._state_bandwidth != previous:
            self._cache_expert(self.expert_inputs)

    @property
    def reward_bandwidth(self) -> float:
        """``h'`` (variance convention); the expert cache does not depend on it."""
        return self._reward_bandwidth

    @reward_bandwidth.setter
    def reward_bandwidth(self, value: float | str) -> None:
        self._reward_bandwidth = self._resolve_bandwidth("reward_bandwidth", value)

    @property
    def memory_budget_bytes(self) -> int:
        """Bound on the temporaries of one call, in bytes."""
        return self._memory_budget_bytes

    @memory_budget_bytes.setter
    def memory_budget_bytes(self, value: int) -> None:
        self._memory_budget_bytes = check_int("memory_budget_bytes", value, minimum=1)

    @property
    def state_metric(self) -> MetricLike:
        return self._state_metric

    @property
    def reward_metric(self) -> MetricLike:
        return self._reward_metric

    @property
    def input_dim(self) -> int:
        """``d_x``."""
        return self.train_unique_inputs.shape[1]

    @property
    def reward_dim(self) -> int:
        """``d_r``."""
        return self.training_rewards.shape[1]

    @property
    def num_training_rewards(self) -> int:
        """``K``, the number of distinct training rewards."""
        return self.training_rewards.shape[0]

    @property
    def num_training_pairs(self) -> int:
        """``m``."""
        return int(self.pair_counts.sum())

    def extra_repr(self) -> str:
        return (
            f"m={self.num_training_pairs}, unique_inputs={self.train_unique_inputs.shape[0]}, "
            f"K={self.num_training_rewards}, d_x={self.input_dim}, d_r={self.reward_dim}, "
            f"h={self._state_bandwidth:g}, h'={self._reward_bandwidth:g}, "
            f"state_metric={_metric_name(self._state_metric)}, reward_metric={_metric_name(self._reward_metric)}"
        )

    # -- the expert cache ---------------------------------------------------------

    def set_expert(self, expert_inputs: Tensor) -> None:
        """Cache the reward-independent state kernel of an expert set.

        Args:
            expert_inputs: ``[n, d_x]`` encoded expert pairs (identical rows are merged).
        """
        x = _check_matrix("expert_inputs", expert_inputs, width=self.input_dim, width_of=" (the width of train_inputs)")
        self._cache_expert(x)
        self._expert_source = (expert_inputs, expert_inputs._version) if isinstance(expert_inputs, Tensor) else None

    @torch.no_grad()
    def _cache_expert(self, x: Tensor) -> None:
        ref = self.train_unique_inputs
        x = x.to(device=ref.device, dtype=ref.dtype, copy=True)  # never alias the caller's tensor
        unique, inverse, counts = torch.unique(x, dim=0, return_inverse=True, return_counts=True)
        log_kernel = self._state_log_kernel(unique)
        weights = torch.cat([counts, counts.new_tensor([-x.shape[0]])])
        self.expert_inputs = x
        self.expert_inverse = inverse
        self.expert_weights = weights.to(ref.dtype)
        self.expert_log_kernel = log_kernel.to(ref.dtype)
        self._cache_scaled_kernel(log_kernel)

    @torch.no_grad()
    def _cache_scaled_kernel(self, log_kernel: Tensor) -> None:
        """Offsets ``max_k G - 2 s`` ``[n_u + 1]`` and the factor ``exp(G - max + s)^T [K, n_u + 1]``."""
        dtype = self.expert_log_kernel.dtype
        row_max, scaled_T = _scaled_kernel(log_kernel, dtype)
        self._expert_row_offset = row_max - 2.0 * _scales(dtype, log_kernel.shape[1])[0]
        self._expert_scaled_kernel_T = scaled_T

    def _apply(self, fn: Callable, recurse: bool = True) -> CKDELikelihood:
        # .to() / .double() / .cuda() land here; the scaled kernel depends on the dtype
        super()._apply(fn, recurse)
        if self.expert_log_kernel is not None:
            self._cache_scaled_kernel(self.expert_log_kernel.double())
        return self

    def _state_log_kernel(self, expert_unique: Tensor) -> Tensor:
        """``[n_u + 1, K]`` float64: rows ``G_ik = logsumexp_{u in k}(-d_s(x_i, x_u)^2 / (2h) + log c_uk)``,
        then the row ``log n_k``."""
        train = self.train_unique_inputs.double()
        center = train.mean(0) if self._state_metric == "euclidean" else None
        xs = _prepare(self._state_metric, expert_unique.double(), center)
        train = _prepare(self._state_metric, train, center)
        counts = self.pair_counts.double()
        pad_input, pad_log_count, block_reward = _reward_blocks(
            self.pair_input_index, self.pair_reward_index, counts.log())
        flat_input = pad_input.reshape(-1)
        flat_log_count = None if bool((pad_log_count == 0).all()) else pad_log_count.reshape(-1)
        n_u, U, K = xs.shape[0], train.shape[0], self.num_training_rewards
        out = torch.empty(n_u + 1, K, dtype=torch.float64, device=xs.device)
        rows = max(1, min(n_u, self._chunk_elements(8) // (U + 2 * flat_input.shape[0])))
        coef = -0.5 / self._state_bandwidth
        for r0 in range(0, n_u, rows):
            log_state, row_term = _log_state_kernel(self._state_metric, xs[r0:r0 + rows], train, coef)
            blocks = log_state[:, flat_input]
            if flat_log_count is not None:
                blocks.add_(flat_log_count)
            G = _logsumexp_(blocks.view(-1, *pad_input.shape))
            if block_reward is not None:
                G = _segment_logsumexp(G, block_reward, K)
            out[r0:r0 + G.shape[0]] = G if row_term is None else G.add_(row_term)
        out[n_u] = torch.zeros(K, dtype=torch.float64, device=xs.device).index_add_(
            0, self.pair_reward_index, counts).log_()
        return out

    def _chunk_elements(self, itemsize: int) -> int:
        """Elements of temporaries one chunk may use: the budget, capped at ``_CHUNK_CAP_BYTES``."""
        return max(1, min(self._memory_budget_bytes, _CHUNK_CAP_BYTES) // itemsize)

    def _use_expert(self, expert_inputs: Tensor | None) -> None:
        if expert_inputs is None:
            if self.expert_log_kernel is None:
                raise ValueError("expert_inputs: got None, but no expert set is cached; call set_expert() first")
            return
        src = self._expert_source
        if src is not None and src[0] is expert_inputs and src[1] == expert_inputs._version:
            return
        cached = self.expert_inputs
        if cached is not None and isinstance(expert_inputs, Tensor) and expert_inputs.shape == cached.shape:
            if torch.equal(expert_inputs.to(cached), cached):
                self._expert_source = (expert_inputs, expert_inputs._version)
                return
        self.set_expert(expert_inputs)

    # -- evaluation ---------------------------------------------------------------

    def forward(self, expert_inputs: Tensor | None, rewards: Tensor) -> Tensor:
        """``log L(R) = sum_i log p_hat(x_i | R)``.

        Args:
            expert_inputs: ``[n, d_x]`` expert pairs, or ``None`` for the cached
                set. The same tensor (or equal values) reuses the cache; a new
                one replaces it.
            rewards: ``[B, d_r]`` reward parameters, or one ``[d_r]`` vector.

        Returns:
            ``[B]`` log-likelihoods (a scalar for one ``[d_r]`` reward), in the
            module's dtype, differentiable in ``rewards``.

        The exact recomputation of underflowing entries is a data-dependent
        branch, so a ``torch.jit.trace`` of this call would freeze it: use it
        eagerly (Pyro's ``jit_compile=False``).
        """
        self._use_expert(expert_inputs)
        if isinstance(rewards, Tensor) and rewards.ndim == 1 and rewards.shape[0] == self.training_rewards.shape[1]:
            value = self._single_reward(rewards)
            if value is not None:
                return value
        R, single = self._check_rewards(rewards)
        parts = [chunk @ self.expert_weights for chunk in self._log_numerators(R)]
        out = parts[0] if len(parts) == 1 else torch.cat(parts)
        return out[0] if single else out

    def per_pair(self, expert_inputs: Tensor | None, rewards: Tensor) -> Tensor:
        """Per expert pair ``log p_hat(x_i | R)``; sums over pairs to :meth:`forward`.

        Args:
            expert_inputs: ``[n, d_x]`` or ``None`` (as :meth:`forward`).
            rewards: ``[B, d_r]`` or one ``[d_r]`` vector.

        Returns:
            ``[B, n]`` (``[n]`` for one reward).
        """
        self._use_expert(expert_inputs)
        R, single = self._check_rewards(rewards)
        parts = [(c[:, :-1] - c[:, -1:])[:, self.expert_inverse] for c in self._log_numerators(R)]
        out = parts[0] if len(parts) == 1 else torch.cat(parts)
        return out[0] if single else out

    # -- the one-reward fast path (NUTS) -----------------------------------------

    def _single_reward(self, rewards: Tensor) -> Tensor | None:
        """``log L(R)`` for one CPU reward ``[d_r]`` with a hand-written gradient, or ``None`` (general path).

        The NUTS case: one reward per call, where the general path's dozen
        small tensor operations and their backward cost several times the
        arithmetic. The same quantities are computed in NumPy on the buffers'
        memory, with the general path's arithmetic (the same scaled product
        with the cached state-kernel factor, the same shifts and clamps), and
        the gradient is chained by hand; one autograd node carries it. With
        ``P_ik = softmax_k(G_ik + lk_k)`` the derivative in the reward kernel is
        ``g_k = sum_i w_i P_ik = f_k (S (w / s))_k`` for the factor
        ``f = exp(lk - shift + s)``, the cached ``S = exp(G - max + s)^T`` and the
        product ``s = f S``; then ``d lk_k / d cos_k = 2 coef (cos_k - 1)``
        (cosine, through the unit vector ``R / max(|R|, eps)``) or
        ``d lk_k / d R = 2 coef (R - R_k)`` (Euclidean), with ``coef = -1 / (2 h')``.
        Applies to the built-in reward metrics, float64/float32 CPU buffers,
        a reward of the buffers' dtype, and one chunk over all ``K`` training
        rewards; ``None`` also when a product entry needs the exact
        recomputation.
        """
        ref = self.training_rewards
        if rewards.dtype != ref.dtype or rewards.device.type != "cpu":
            return None
        fast = self._fast_arrays()
        if fast is None:
            return None
        R = rewards.detach().numpy()
        if not math.isfinite(float(R.sum())):
            return None  # the general path raises the error
        metric, train, S, offset, w, center, coef, scale, floor, threshold, eps = fast[1:]
        live = None
        if metric == "cosine":
            norm = math.sqrt(float(R @ R))
            nc = norm if norm >= eps else eps
            unit = R / nc
            cm1 = train @ unit - 1.0
            if -4.0 * coef <= scale - floor:
                factor = np.exp(coef * (cm1 * cm1) + scale)
            else:  # as _reward_factor: shift by the largest lk, clamp at the floor
                sq = cm1 * cm1
                arg = coef * (sq - sq.min()) + scale
                live = arg >= floor
                factor = np.exp(np.maximum(arg, floor))
        else:
            diff = (R - center) - train  # [K, d]
            sq = np.einsum("kd,kd->k", diff, diff)
            arg = coef * (sq - sq.min()) + scale
            live = arg >= floor
            factor = np.exp(np.maximum(arg, floor))
        scaled = factor @ S  # [r]
        if float(scaled.min()) < threshold:
            return None
        value = torch.from_numpy(np.asarray((np.log(scaled) + offset) @ w))
        if not (rewards.requires_grad and torch.is_grad_enabled()):
            return value
        g = (S @ (w / scaled)) * factor  # d log L / d lk_k
        if live is not None:
            g = np.where(live, g, 0.0)
        if metric == "cosine":
            g_unit = (g * cm1) @ train * (2.0 * coef)
            grad = g_unit / nc if norm < eps else (g_unit - (g_unit @ unit) * unit) / nc
        else:
            grad = (g @ diff) * (2.0 * coef)
        return _SingleRewardLogLik.apply(rewards, value, torch.from_numpy(np.asarray(grad, dtype=R.dtype)))

    def _fast_arrays(self) -> tuple | None:
        """NumPy views of what :meth:`_single_reward` needs, cached while the buffers and settings stay."""
        key = (self._expert_scaled_kernel_T, self._prepared_rewards, self.expert_weights, self._reward_center,
               self._reward_bandwidth, self._memory_budget_bytes, self._direct_max_elements)
        fast = self._fast_cache
        if fast is None or not all(a is b for a, b in zip(fast[0], key)):
            self._fast_cache = fast = self._build_fast_arrays(key)
        return fast if fast[1] is not None else None

    def _build_fast_arrays(self, key: tuple) -> tuple | None:
        ref, S = self.training_rewards, self._expert_scaled_kernel_T
        metric = self._reward_metric
        K, d = ref.shape
        if (S is None or ref.device.type != "cpu" or ref.dtype not in (torch.float64, torch.float32)
                or self._direct_max_elements > 0 or metric not in METRICS or self._plan(1)[1] != K
                or (metric == "euclidean" and K * d > _DIRECT_MAX_ELEMENTS)):
            return (key, None)
        chunk = self._cached_chunk()
        center = None if self._reward_center is None else self._reward_center.numpy()
        return (key, metric, self._prepared_rewards.numpy(), S.numpy(), chunk.offset.numpy(),
                self.expert_weights.numpy(), center, -0.5 / self._reward_bandwidth, chunk.scale, chunk.floor,
                chunk.threshold, COSINE_NORM_EPS)

    def _check_rewards(self, rewards: Tensor) -> tuple[Tensor, bool]:
        R = rewards if isinstance(rewards, Tensor) else as_tensor("rewards", rewards)
        d_r = self.training_rewards.shape[1]
        if R.ndim not in (1, 2) or R.shape[-1] != d_r:
            raise ValueError(f"rewards: got shape {tuple(R.shape)}, expected [B, {d_r}] or [{d_r}]")
        if R.is_floating_point() and not _all_finite(R):
            raise ValueError("rewards: contains NaN or inf, expected finite values")
        ref = self.training_rewards
        R = R.to(device=ref.device, dtype=ref.dtype)
        return (R[None], True) if R.ndim == 1 else (R, False)

    def _plan(self, B: int) -> tuple[int, int]:
        """Chunk sizes ``(B_chunk, K_chunk)`` keeping one step's temporaries within budget.

        One step holds about ``4 B_c K_c`` (reward kernel, its exp, distances)
        and ``4 B_c (n_u + 1)`` (products, logs, masks) values, plus, when the
        training rewards are split (``K_c < K``), ``2 (n_u + 1) K_c`` for the
        chunk's scaled state kernel (otherwise the cached one is used).
        """
        budget = self._chunk_elements(self.training_rewards.element_size())
        rows, K = self.expert_log_kernel.shape[0], self.training_rewards.shape[0]
        if 4 * K + 4 * rows <= budget:
            k_step, fixed = K, 0
        else:
            k_step = max(1, min(K, (budget - 4 * rows) // (4 + 2 * rows)))
            fixed = 2 * rows * k_step
        b_step = max(1, min(B, (budget - fixed) // (4 * k_step + 4 * rows)))
        return b_step, k_step

    def _log_numerators(self, R: Tensor) -> Iterator[Tensor]:
        """For chunks of rewards ``R [B, d_r]``, tensors ``L [B_c, n_u + 1]`` with
        ``L_bi + c_b = logsumexp_k(G_ik + lk_k(R_b))`` for some per-reward constant ``c_b``.

        The last column (the cached ``log n_k`` row) gives the normaliser.
        :meth:`forward` and :meth:`per_pair` do not depend on ``c_b`` (the
        expert weights sum to zero; per-pair values are differences with the
        last column), so a per-reward shift never has to be added back.
        """
        B, K = R.shape[0], self.training_rewards.shape[0]
        if B == 0:
            yield R.new_zeros(0, self.expert_log_kernel.shape[0])
            return
        b_step, k_step = self._plan(B)
        Rp = _prepare(self._reward_metric, R, self._reward_center)
        if k_step == K:
            chunk = self._cached_chunk()
            for b0 in range(0, B, b_step):
                yield self._reduce(Rp if b_step >= B else Rp[b0:b0 + b_step], 0, chunk)[0]
            return
        for b0 in range(0, B, b_step):
            acc = None
            for k0 in range(0, K, k_step):
                L, shift = self._reduce(Rp[b0:b0 + b_step], k0, self._kernel_chunk(k0, k0 + k_step))
                L = L if shift is None else L + shift
                acc = L if acc is None else torch.logaddexp(acc, L)
            yield acc

    def _cached_chunk(self) -> _KernelChunk:
        G = self.expert_log_kernel
        return _KernelChunk(G, self._expert_row_offset, self._expert_scaled_kernel_T, *_scales(G.dtype, G.shape[1]))

    def _kernel_chunk(self, k0: int, k1: int) -> _KernelChunk:
        """Columns ``k0:k1`` of the cached kernel with their own scaling (when ``K`` is split)."""
        G = self.expert_log_kernel[:, k0:k1]
        scales = _scales(G.dtype, G.shape[1])
        row_max, scaled_T = _scaled_kernel(G, G.dtype)
        return _KernelChunk(G, row_max - 2.0 * scales[0], scaled_T, *scales)

    def _reduce(self, Rp: Tensor, k0: int, chunk: _KernelChunk) -> tuple[Tensor, Tensor | None]:
        """``(L [B_c, n_u + 1], shift [B_c, 1] or None)`` with ``L + shift = logsumexp_k(G_ik + lk_k)``
        over the chunk's training rewards (``None`` meaning 0).

        A matrix product of the scaled factors of :func:`_scales`; sums below
        its threshold are recomputed exactly.
        """
        if Rp.shape[0] * chunk.G.numel() <= self._direct_max_elements:
            lk = self._log_reward_kernel(Rp, k0, k0 + chunk.G.shape[1])
            return torch.logsumexp(lk[:, None, :] + chunk.G, dim=-1), None
        factor, shift = self._reward_factor(Rp, k0, chunk)
        scaled = factor @ chunk.scaled_T
        if float(scaled.detach().amin()) >= chunk.threshold:
            return scaled.log() + chunk.offset, shift
        underflow = scaled < chunk.threshold
        L = scaled.clamp_min(chunk.threshold).log() + chunk.offset
        return self._exact_entries(L, underflow, Rp, k0, chunk.G, shift), shift

    def _log_reward_kernel(self, Rp: Tensor, k0: int, k1: int) -> Tensor:
        """Exact ``lk [B_c, k1 - k0] = -d_r(R, R_k)^2 / (2 h')`` for prepared rewards."""
        sq = _prepared_squared_distance(self._reward_metric, Rp, self._prepared_rewards[k0:k1])
        return sq * (-0.5 / self._reward_bandwidth)

    def _reward_factor(self, Rp: Tensor, k0: int, chunk: _KernelChunk) -> tuple[Tensor, Tensor | None]:
        """``exp(lk - shift + s)`` ``[B_c, K_c]`` (argument clamped below at the floor) and ``shift [B_c, 1]``.

        ``shift`` is ``max_k lk`` (``None``: no shift, for the cosine
        distance when ``lk`` in ``[-2 / h', 0]`` already fits the float range).
        """
        train = self._prepared_rewards[k0:k0 + chunk.G.shape[1]]
        coef = -0.5 / self._reward_bandwidth
        metric = self._reward_metric
        if metric == "cosine" and -4.0 * coef <= chunk.scale - chunk.floor:
            cos_minus_one = torch.addmm(Rp.new_full((), -1.0), Rp, train.T)
            arg = torch.addcmul(Rp.new_full((), chunk.scale), cos_minus_one, cos_minus_one, value=coef)
            return torch.exp(arg), None
        row_sq = None
        if metric == "euclidean" and Rp.shape[0] * train.shape[0] * train.shape[1] > _DIRECT_MAX_ELEMENTS:
            # |R_k|^2 - 2 R.R_k; the missing |R|^2 is a per-reward constant, carried in the shift
            sq = torch.addmm(self._reward_sq_norms[k0:k0 + train.shape[0]], Rp, train.T, alpha=-2.0)
            row_sq = Rp.square().sum(1, keepdim=True)
        else:
            sq = _prepared_squared_distance(metric, Rp, train)
        least = sq.detach().amin(1, keepdim=True)
        arg = torch.add(Rp.new_full((), chunk.scale), sq - least, alpha=coef)
        shift = coef * (least if row_sq is None else least + row_sq)
        return torch.exp(arg.clamp_min(chunk.floor)), shift

    def _exact_entries(
        self, L: Tensor, mask: Tensor, Rp: Tensor, k0: int, G: Tensor, shift: Tensor | None
    ) -> Tensor:
        """``L`` with the entries where ``mask`` is set recomputed as exact logsumexps (minus ``shift``)."""
        b, i = mask.nonzero(as_tuple=True)
        rows, local = torch.unique(b, return_inverse=True)
        lk = self._log_reward_kernel(Rp[rows], k0, k0 + G.shape[1])
        step = max(1, self._memory_budget_bytes // (2 * G.shape[1] * G.element_size()))
        exact = torch.cat([
            torch.logsumexp(lk[local[s:s + step]] + G[i[s:s + step]], dim=1) for s in range(0, b.shape[0], step)
        ])
        if shift is not None:
            exact = exact - shift[b, 0]
        return L.index_put((b, i), exact)

    # -- storage ------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write the training data, hyperparameters and expert set to a safetensors file.

        Written atomically (temporary file then ``os.replace``) through
        :func:`kdbirl.io.save_tensors`, with JSON metadata carrying the format
        version. A callable metric is recorded as ``"callable"``; pass it again
        to :meth:`load`.
        """
        tensors = {name: getattr(self, name) for name in _DATA_BUFFERS}
        if self.expert_inputs is not None:
            tensors["expert_inputs"] = self.expert_inputs
        meta = {
            "state_bandwidth": self._state_bandwidth, "reward_bandwidth": self._reward_bandwidth,
            "state_metric": _metric_name(self._state_metric), "reward_metric": _metric_name(self._reward_metric),
            "memory_budget_bytes": self._memory_budget_bytes,
            "dtype": str(self.training_rewards.dtype).removeprefix("torch."),
            "encoding": self.encoding,
        }
        io.save_tensors(path, tensors, kind=FORMAT_KIND, metadata=meta, version=FORMAT_VERSION)

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        state_metric: Metric | None = None,
        reward_metric: Metric | None = None,
    ) -> CKDELikelihood:
        """Read a file written by :meth:`save` (never unpickles).

        Args:
            path: the file.
            state_metric, reward_metric: the callables, where the saved module used them.

        Raises:
            ValueError: missing, truncated or corrupted file, another kind or
                format version, or inconsistent contents.
        """
        tensors, meta = io.load_tensors(path, kind=FORMAT_KIND, version=FORMAT_VERSION)
        try:
            merged = _merged_from_tensors(tensors)
            kwargs = _kwargs_from_metadata(meta, state_metric, reward_metric)
        except (KeyError, TypeError) as exc:
            raise ValueError(f"path: {str(path)!r} has incomplete or malformed contents ({exc!r})") from None
        lik = cls.from_merged(merged, **kwargs)
        if "expert_inputs" in tensors:
            lik.set_expert(tensors["expert_inputs"])
        return lik


def _all_finite(t: Tensor) -> bool:
    if t.numel() <= 16:  # one host round trip instead of two kernels (the NUTS path)
        return all(math.isfinite(v) for v in t.detach().reshape(-1).tolist())
    return bool(torch.isfinite(t).all())


def _after_load_state_dict(module: nn.Module, incompatible_keys: Any) -> None:
    """After ``load_state_dict`` the data and the expert set may be others: re-derive what depends on them."""
    module._expert_source = None
    module._derive_reward_buffers()
    if module.expert_log_kernel is not None:
        module._cache_scaled_kernel(module.expert_log_kernel.double())
    else:
        module._expert_row_offset = module._expert_scaled_kernel_T = None


def _default_dtype(*tensors: Any) -> torch.dtype:
    dtypes = [t.dtype for t in tensors if isinstance(t, Tensor) and t.is_floating_point()]
    if not dtypes:
        return torch.float64
    dtype = dtypes[0]
    for other in dtypes[1:]:
        dtype = torch.promote_types(dtype, other)
    return dtype


class _SingleRewardLogLik(torch.autograd.Function):
    """A value with a precomputed gradient: ``apply(R, value, grad)`` is ``value`` with ``d value / dR = grad``."""

    @staticmethod
    def forward(ctx: Any, R: Tensor, value: Tensor, grad: Tensor) -> Tensor:
        ctx.grad = grad  # not an input or output of this node: no need for save_for_backward
        return value

    @staticmethod
    def backward(ctx: Any, grad_output: Tensor) -> tuple[Tensor, None, None]:
        return grad_output * ctx.grad, None, None


class _KernelChunk(NamedTuple):
    """Columns of the cached state kernel, ready for the shifted product (see :func:`_scales`)."""

    G: Tensor  # [r, K_c] log kernel
    offset: Tensor  # [r] row maxima minus 2 s
    scaled_T: Tensor  # [K_c, r] exp(G - max + s), flushed below the floor
    scale: float
    floor: float
    threshold: float


def _scales(dtype: torch.dtype, k: int) -> tuple[float, float, float]:
    """Scale ``s``, floor and threshold of the shifted product over ``k`` training rewards.

    Both factors are ``exp(x - max + s)`` with ``x - max + s`` clamped below
    at ``floor = log(sqrt(tiny))`` (the state-kernel factor is flushed to 0
    there): every nonzero product is then a normal number (subnormal operands
    slow matrix products down a hundredfold), and with
    ``s = (log(max_float) - log(k) - 1) / 2`` a sum of ``k`` products cannot
    overflow. A clamped or flushed term is off by less than ``sqrt(tiny) e^s``,
    so a sum of at least ``threshold = k sqrt(tiny) e^s / eps`` is accurate to
    about ``eps`` relative; below it the entry is recomputed exactly.
    """
    info = torch.finfo(dtype)
    scale = 0.5 * (math.log(info.max) - math.log(max(k, 1)) - 1.0)
    floor = 0.5 * math.log(info.tiny)
    return scale, floor, max(k, 1) * math.exp(floor + scale) / info.eps


def _scaled_kernel(log_kernel: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Row maxima ``[r]`` and the factor ``exp(G - max + s)^T [k, r]`` (flushed below the floor), in ``dtype``."""
    scale, floor, _ = _scales(dtype, log_kernel.shape[1])
    row_max = log_kernel.amax(1, keepdim=True)
    arg = log_kernel - row_max
    arg.add_(scale)
    flushed = arg < floor
    scaled = arg.clamp_min_(floor).exp_().masked_fill_(flushed, 0.0).to(dtype)
    return row_max[:, 0].to(dtype), scaled.T.contiguous()


def _logsumexp_(values: Tensor) -> Tensor:
    """In-place logsumexp over the last dimension (``values`` is overwritten); rows need one finite entry."""
    top = values.amax(-1, keepdim=True)
    return values.sub_(top).exp_().sum(-1).log_().add_(top[..., 0])


def _log_state_kernel(metric: MetricLike, x: Tensor, train: Tensor, coef: float) -> tuple[Tensor, Tensor | None]:
    """``coef * d_s(x, u)^2`` ``[r, U]`` for prepared points, less a per-row term returned apart (``[r, 1]`` or None).

    For the Euclidean metric the row term ``coef |x|^2`` is left out of the
    ``[r, U]`` matrix (one ``addmm`` pass) and added after the reduction over
    ``u``, which it does not depend on.
    """
    if metric == "euclidean":
        log_state = torch.addmm((coef * train.square().sum(1))[None], x, train.T, alpha=-2.0 * coef)
        return log_state, coef * x.square().sum(1, keepdim=True)
    return _prepared_squared_distance(metric, x, train).mul_(coef), None


def _reward_blocks(
    pair_input_index: Tensor, pair_reward_index: Tensor, log_counts: Tensor
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Group the ``P`` (input, reward) combinations by reward into padded blocks.

    Blocks have ``L = ceil(P / K)`` slots; a reward with more combinations
    spans several blocks, so there are at most ``2 K`` blocks and ``4 P`` slots.

    Returns:
        ``pad_input [K_b, L]`` (input of each slot), ``pad_log_count [K_b, L]``
        (``log c``, ``-inf`` in padding slots) and ``block_reward [K_b]``, or
        ``None`` when block ``k`` is reward ``k``.
    """
    P, K = pair_reward_index.shape[0], int(pair_reward_index.max()) + 1
    slots = -(-P // K)
    order = torch.argsort(pair_reward_index, stable=True)
    reward = pair_reward_index[order]
    per_reward = torch.bincount(reward, minlength=K)
    blocks_per_reward = -(-per_reward // slots)
    first_pair = torch.cumsum(per_reward, 0) - per_reward
    first_block = torch.cumsum(blocks_per_reward, 0) - blocks_per_reward
    rank = torch.arange(P, device=order.device) - first_pair[reward]
    block, slot = first_block[reward] + rank // slots, rank % slots
    n_blocks = int(blocks_per_reward.sum())
    pad_input = torch.zeros(n_blocks, slots, dtype=torch.long, device=order.device)
    pad_input[block, slot] = pair_input_index[order]
    pad_log_count = torch.full((n_blocks, slots), -math.inf, dtype=log_counts.dtype, device=order.device)
    pad_log_count[block, slot] = log_counts[order]
    if n_blocks == K:
        return pad_input, pad_log_count, None
    return pad_input, pad_log_count, torch.repeat_interleave(torch.arange(K, device=order.device), blocks_per_reward)


def _segment_logsumexp(values: Tensor, segment: Tensor, n_segments: int) -> Tensor:
    """``[r, n_segments]`` logsumexp of ``values [r, P]`` over columns grouped by ``segment [P]``.

    Empty segments give ``-inf``.
    """
    index = segment.expand(values.shape[0], -1)
    seg_max = values.new_full((values.shape[0], n_segments), -math.inf)
    seg_max.scatter_reduce_(1, index, values, "amax")
    total = values.new_zeros(values.shape[0], n_segments)
    total.scatter_add_(1, index, torch.exp(values - seg_max.gather(1, index)))
    return total.log_() + seg_max


def _merged_from_tensors(tensors: dict[str, Tensor]) -> MergedPairs:
    """Validate saved training data (a file can be edited by anyone)."""
    inputs = _check_matrix("train_unique_inputs", tensors["train_unique_inputs"])
    rewards = _check_matrix("training_rewards", tensors["training_rewards"])
    pin, pk, counts = (tensors[k] for k in ("pair_input_index", "pair_reward_index", "pair_counts"))
    P = pin.shape[0] if pin.ndim == 1 else -1
    for name, t, hi in (("pair_input_index", pin, inputs.shape[0]), ("pair_reward_index", pk, rewards.shape[0]),
                        ("pair_counts", counts, None)):
        if t.ndim != 1 or t.shape[0] != P or t.dtype != torch.int64 or P == 0:
            raise ValueError(f"{name}: got shape {tuple(t.shape)} and dtype {t.dtype}, expected [{P}] int64 (P >= 1)")
        lo, top = int(t.min()), int(t.max())
        if lo < (1 if hi is None else 0) or (hi is not None and top >= hi):
            raise ValueError(f"{name}: got values in [{lo}, {top}], expected [{1 if hi is None else 0}, {hi or 'inf'})")
    merged = MergedPairs(inputs.double(), rewards.double(), pin, pk, counts)
    if (merged.reward_counts() == 0).any() or (merged.input_counts() == 0).any():
        raise ValueError("pair_reward_index: every saved reward and input must have at least one pair")
    return merged


def _kwargs_from_metadata(meta: dict[str, Any], state_metric: Metric | None, reward_metric: Metric | None) -> dict:
    dtypes = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32, "float64": torch.float64}
    if meta["dtype"] not in dtypes:
        raise ValueError(f"dtype: got {meta['dtype']!r} in the file, expected one of {tuple(dtypes)}")
    metrics = {}
    for name, given in (("state_metric", state_metric), ("reward_metric", reward_metric)):
        saved = meta[name]
        if saved == "callable" and given is None:
            raise ValueError(f"{name}: the file was saved with a callable metric; pass it to load({name}=...)")
        metrics[name] = given if given is not None else saved
    encoding = meta.get("encoding")
    if encoding is not None and not isinstance(encoding, str):
        raise ValueError(f"encoding: got {encoding!r} in the file, expected a string or null")
    return dict(
        state_bandwidth=meta["state_bandwidth"], reward_bandwidth=meta["reward_bandwidth"],
        memory_budget_bytes=meta["memory_budget_bytes"], dtype=dtypes[meta["dtype"]], encoding=encoding, **metrics,
    )


# ----------------------------------------------------------------------------- cross-validation


@dataclass(frozen=True)
class BandwidthSelection:
    """Result of :func:`select_bandwidths_cv`."""

    state_bandwidth: float
    """The chosen ``h``."""
    reward_bandwidth: float
    """The chosen ``h'``."""
    scores: Tensor
    """``[len(state_bandwidths), len(reward_bandwidths)]`` float64 mean held-out
    ``log p_hat(x_j | R_j)`` per training pair."""
    state_bandwidths: tuple[float, ...]
    """The candidate ``h`` values (rows of ``scores``)."""
    reward_bandwidths: tuple[float, ...]
    """The candidate ``h'`` values (columns of ``scores``)."""


def _check_grid(name: str, values: Sequence[float]) -> tuple[float, ...]:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__len__") or len(values) == 0:
        raise ValueError(f"{name}: got {values!r}, expected a non-empty sequence of positive numbers")
    return tuple(check_float(f"{name}[{i}]", v, low=0.0, low_open=True) for i, v in enumerate(values))


def select_bandwidths_cv(
    train_inputs: Tensor,
    train_rewards: Tensor,
    *,
    state_bandwidths: Sequence[float] = DEFAULT_CV_GRID,
    reward_bandwidths: Sequence[float] = DEFAULT_CV_GRID,
    n_folds: int = 5,
    state_metric: MetricLike = "euclidean",
    reward_metric: MetricLike = "cosine",
    memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES,
    seed: int = 0,
) -> BandwidthSelection:
    """Choose ``(h, h')`` on a grid by likelihood cross-validation over reward groups.

    The ``K`` distinct training rewards are split at random (seeded) into
    ``n_folds`` groups. For each group, the CKDE is fitted on the pairs of the
    other rewards and scores each held-out pair by ``log p_hat(x_j | R_j)``
    under its own reward. The pair with the highest mean score over all
    ``m`` pairs wins (ties: the first in grid order).

    Args:
        train_inputs: ``[m, d_x]`` encoded training pairs.
        train_rewards: ``[m, d_r]`` the reward parameters of each pair.
        state_bandwidths: candidate ``h`` values.
        reward_bandwidths: candidate ``h'`` values.
        n_folds: number of reward groups, in ``[2, K]``.
        state_metric, reward_metric, memory_budget_bytes: as :class:`CKDELikelihood`.
        seed: seed of the split.

    Returns:
        The :class:`BandwidthSelection`.
    """
    merged = _merge_pair_rewards(train_inputs, train_rewards)
    hs, hrs = _check_grid("state_bandwidths", state_bandwidths), _check_grid("reward_bandwidths", reward_bandwidths)
    K = merged.rewards.shape[0]
    n_folds = check_int("n_folds", n_folds, minimum=2)
    if n_folds > K:
        raise ValueError(f"n_folds: got {n_folds}, expected at most the number of distinct training rewards ({K})")
    gen = torch.Generator().manual_seed(check_seed("seed", seed))
    fold_of_reward = torch.empty(K, dtype=torch.long)
    fold_of_reward[torch.randperm(K, generator=gen)] = torch.arange(K) % n_folds
    fold_of_pair = fold_of_reward[merged.pair_reward_index]
    scores = torch.zeros(len(hs), len(hrs), dtype=torch.float64)
    for fold in range(n_folds):
        held = fold_of_pair == fold
        lik = CKDELikelihood.from_merged(
            merged.subset(~held), state_bandwidth=hs[0], reward_bandwidth=hrs[0], state_metric=state_metric,
            reward_metric=reward_metric, memory_budget_bytes=memory_budget_bytes)
        test = merged.subset(held)
        lik.set_expert(test.unique_inputs)
        for a, h in enumerate(hs):
            lik.state_bandwidth = h
            for b, h_r in enumerate(hrs):
                lik.reward_bandwidth = h_r
                scores[a, b] += _held_out_score(lik, test)
    scores /= merged.n_pairs
    best = int(torch.argmax(scores))  # first maximum in row-major (grid) order
    return BandwidthSelection(hs[best // len(hrs)], hrs[best % len(hrs)], scores, hs, hrs)


def _held_out_score(lik: CKDELikelihood, test: MergedPairs) -> float:
    """``sum_j log p_hat(x_j | R_j)`` over held-out pairs; ``lik``'s expert set is ``test.unique_inputs``."""
    n_u = test.unique_inputs.shape[0]
    step = max(1, lik.memory_budget_bytes // (8 * n_u))
    total = 0.0
    for k0 in range(0, test.rewards.shape[0], step):
        in_chunk = (test.pair_reward_index >= k0) & (test.pair_reward_index < k0 + step)
        with torch.no_grad():
            logp = lik.per_pair(None, test.rewards[k0:k0 + step]).double()  # [K_c, n_u]
        rows = test.pair_reward_index[in_chunk] - k0
        total += float((logp[rows, test.pair_input_index[in_chunk]] * test.pair_counts[in_chunk]).sum())
    return total
