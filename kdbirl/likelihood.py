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

The log-space reduction is a matrix product of ``exp(G - max_k G)`` (shifted
per expert row) with ``exp(lk - max_k lk)`` (shifted per reward), with the
shifts added back after the log, so an expert pair far from every training
pair stays finite. Where that product underflows (both shifts large at once,
detected as a scaled sum below ``sqrt(finfo.tiny)``), the entry is recomputed
exactly as a logsumexp; so the result is exact in log space in every case.
Small problems (one reward, as in NUTS) skip the product and take the
logsumexp directly.

Memory: the temporaries of one call are bounded by ``memory_budget_bytes``
(default 256 MiB) by chunking over rewards and, when one reward against all
``K`` training rewards would not fit, over training rewards too (partial
results combined with ``logaddexp``). The cache itself holds ``(n_u + 1) x K``
values. When gradients are recorded, each chunk's saved intermediates (about
``B_chunk x (K_chunk + n_u)`` values) live until ``backward``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, Union

import torch
from torch import Tensor, nn

from kdbirl import io
from kdbirl._validate import as_tensor, check_float, check_int, check_seed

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
_RULE_SAMPLE_SIZE = 2048
_DIRECT_MAX_ELEMENTS = 2**15  # below this many terms a broadcast logsumexp beats a product


# ----------------------------------------------------------------------------- distances


def _unit(z: Tensor) -> Tensor:
    """Rows scaled to unit norm; a zero row stays zero (norm clamped to ``COSINE_NORM_EPS``)."""
    return z * torch.rsqrt(z.square().sum(-1, keepdim=True).clamp_min(COSINE_NORM_EPS**2))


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

    Built by :func:`merge_training_pairs`; every reward and every input occurs
    in at least one combination.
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
    inputs = _check_matrix("train_inputs", train_inputs).to(torch.float64)
    params = _check_matrix("reward_params", reward_params).to(torch.float64)
    index = torch.as_tensor(reward_index)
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
    counts = torch.ones(points.shape[0], dtype=torch.long) if counts is None else torch.as_tensor(counts).long()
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
    ``expert_log_kernel [n_u + 1, K]``. Hyperparameters (bandwidths, metrics)
    are not in ``state_dict()``; :meth:`save` / :meth:`load` keep everything.
    """

    _direct_max_elements = 0  # product path always; tests may raise it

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
        self.register_buffer("train_unique_inputs", merged.unique_inputs.to(dtype))
        self.register_buffer("training_rewards", merged.rewards.to(dtype))
        self.register_buffer("pair_input_index", merged.pair_input_index)
        self.register_buffer("pair_reward_index", merged.pair_reward_index)
        self.register_buffer("pair_counts", merged.pair_counts)
        self.register_buffer("_log_reward_counts", merged.reward_counts().to(dtype).log(), persistent=False)
        center = merged.rewards.mean(0).to(dtype) if self._reward_metric == "euclidean" else None
        self.register_buffer("_reward_center", center, persistent=False)
        self.register_buffer(
            "_prepared_rewards", _prepare(self._reward_metric, self.training_rewards, center), persistent=False)
        for name in ("expert_inputs", "expert_inverse", "expert_weights", "expert_log_kernel"):
            self.register_buffer(name, None)
        # derived from expert_log_kernel (see _cache_scaled_kernel); not saved
        self.register_buffer("_expert_row_max", None, persistent=False)
        self.register_buffer("_expert_scaled_kernel_T", None, persistent=False)
        self.register_load_state_dict_post_hook(_after_load_state_dict)
        self._state_bandwidth = self._resolve_bandwidth("state_bandwidth", state_bandwidth, merged)
        self._reward_bandwidth = self._resolve_bandwidth("reward_bandwidth", reward_bandwidth, merged)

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
        x = x.to(device=ref.device, dtype=ref.dtype)
        unique, inverse, counts = torch.unique(x, dim=0, return_inverse=True, return_counts=True)
        reward_counts = torch.zeros(self.num_training_rewards, dtype=torch.float64, device=ref.device)
        reward_counts.index_add_(0, self.pair_reward_index, self.pair_counts.double())
        log_kernel = torch.cat([self._state_log_kernel(unique), reward_counts.log()[None]])
        weights = torch.cat([counts, counts.new_tensor([-x.shape[0]])])
        self.expert_inputs = x
        self.expert_inverse = inverse
        self.expert_weights = weights.to(ref.dtype)
        self.expert_log_kernel = log_kernel.to(ref.dtype)
        self._cache_scaled_kernel(log_kernel)

    @torch.no_grad()
    def _cache_scaled_kernel(self, log_kernel: Tensor) -> None:
        """Row maxima ``[n_u + 1]`` and ``exp(G - max) ^T [K, n_u + 1]`` of the cached kernel."""
        row_max = log_kernel.amax(1)
        dtype = self.expert_log_kernel.dtype
        self._expert_row_max = row_max.to(dtype)
        self._expert_scaled_kernel_T = torch.exp(log_kernel - row_max[:, None]).T.contiguous().to(dtype)

    def _state_log_kernel(self, expert_unique: Tensor) -> Tensor:
        """``G [n_u, K]``: ``logsumexp_{u in k}(-d_s(x_i, x_u)^2 / (2h) + log c_uk)``, in float64."""
        train = self.train_unique_inputs.double()
        center = train.mean(0) if self._state_metric == "euclidean" else None
        xs = _prepare(self._state_metric, expert_unique.double(), center)
        train = _prepare(self._state_metric, train, center)
        pin, pk = self.pair_input_index, self.pair_reward_index
        log_counts = self.pair_counts.double().log()
        n_u, U, P, K = xs.shape[0], train.shape[0], pin.shape[0], self.num_training_rewards
        budget = max(1, self._memory_budget_bytes // 8)
        p_step = max(1, min(P, budget // 4 - U))
        rows = max(1, min(n_u, budget // (U + 4 * p_step + 2 * K)))
        out = torch.empty(n_u, K, dtype=torch.float64, device=xs.device)
        for r0 in range(0, n_u, rows):
            sq = _prepared_squared_distance(self._state_metric, xs[r0:r0 + rows], train)
            log_state = sq.mul_(-0.5 / self._state_bandwidth)
            acc = None
            for p0 in range(0, P, p_step):
                part = _segment_logsumexp(
                    log_state[:, pin[p0:p0 + p_step]] + log_counts[p0:p0 + p_step], pk[p0:p0 + p_step], K)
                acc = part if acc is None else torch.logaddexp(acc, part)
            out[r0:r0 + rows] = acc
        return out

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
        """
        self._use_expert(expert_inputs)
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

    def _check_rewards(self, rewards: Tensor) -> tuple[Tensor, bool]:
        R = rewards if isinstance(rewards, Tensor) else as_tensor("rewards", rewards)
        d_r = self.training_rewards.shape[1]
        if R.ndim not in (1, 2) or R.shape[-1] != d_r:
            raise ValueError(f"rewards: got shape {tuple(R.shape)}, expected [B, {d_r}] or [{d_r}]")
        if R.is_floating_point() and not bool(torch.isfinite(R).all()):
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
        budget = max(1, self._memory_budget_bytes // self.training_rewards.element_size())
        rows, K = self.expert_log_kernel.shape[0], self.training_rewards.shape[0]
        if 4 * K + 4 * rows <= budget:
            k_step, fixed = K, 0
        else:
            k_step = max(1, min(K, (budget - 4 * rows) // (4 + 2 * rows)))
            fixed = 2 * rows * k_step
        b_step = max(1, min(B, (budget - fixed) // (4 * k_step + 4 * rows)))
        return b_step, k_step

    def _log_numerators(self, R: Tensor) -> Iterator[Tensor]:
        """For chunks of rewards ``R [B, d_r]``: ``[B_c, n_u + 1]`` ``logsumexp_k(G_ik + lk_k(R))``.

        The last column (the cached ``log n_k`` row) is the normaliser.
        """
        B = R.shape[0]
        if B == 0:
            yield R.new_zeros(0, self.expert_log_kernel.shape[0])
            return
        b_step, k_step = self._plan(B)
        K = self.training_rewards.shape[0]
        Rp = _prepare(self._reward_metric, R, self._reward_center)
        shared = (self.expert_log_kernel, self._expert_row_max, self._expert_scaled_kernel_T) if k_step == K else None
        for b0 in range(0, B, b_step):
            acc = None
            for k0 in range(0, K, k_step):
                chunk = shared if shared is not None else self._kernel_chunk(k0, k0 + k_step)
                part = self._reduce(Rp[b0:b0 + b_step], k0, chunk)
                acc = part if acc is None else torch.logaddexp(acc, part)
            yield acc

    def _kernel_chunk(self, k0: int, k1: int) -> tuple[Tensor, Tensor, Tensor]:
        """Columns ``k0:k1`` of the cached kernel, their row maxima and scaled exp (transposed)."""
        G = self.expert_log_kernel[:, k0:k1]
        row_max = G.amax(1)
        return G, row_max, torch.exp(G - row_max[:, None]).T

    def _reduce(self, Rp: Tensor, k0: int, chunk: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        """``[B_c, n_u + 1]`` ``logsumexp_k(G_ik + lk_k)`` over the columns of one kernel chunk.

        A product of exponentials shifted per expert row and per reward. A
        scaled sum of at least ``tiny * K_c / eps`` has a relative error of at
        most about ``eps`` from terms that underflowed (each off by at most
        ``tiny``); smaller sums are recomputed exactly.
        """
        G, row_max, scaled_T = chunk
        train = self._prepared_rewards[k0:k0 + G.shape[1]]
        log_reward = _prepared_squared_distance(self._reward_metric, Rp, train) * (-0.5 / self._reward_bandwidth)
        if Rp.shape[0] * G.numel() <= self._direct_max_elements:
            return torch.logsumexp(log_reward[:, None, :] + G, dim=-1)
        col_max = log_reward.detach().amax(1, keepdim=True)
        scaled = torch.exp(log_reward - col_max) @ scaled_T
        info = torch.finfo(scaled.dtype)
        threshold = info.tiny * G.shape[1] / info.eps
        out = scaled.clamp_min(threshold).log() + col_max + row_max
        underflow = scaled < threshold
        if bool(underflow.any()):
            out = self._exact_entries(out, underflow, log_reward, G)
        return out

    def _exact_entries(self, out: Tensor, mask: Tensor, log_reward: Tensor, G: Tensor) -> Tensor:
        """Recompute the entries of ``out`` where ``mask`` is set as exact logsumexps."""
        b, i = mask.nonzero(as_tuple=True)
        step = max(1, self._memory_budget_bytes // (2 * G.shape[1] * G.element_size()))
        exact = [
            torch.logsumexp(log_reward[b[s:s + step]] + G[i[s:s + step]], dim=1)
            for s in range(0, b.shape[0], step)
        ]
        return out.index_put((b, i), torch.cat(exact))

    # -- storage ------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write the training data, hyperparameters and expert set to a safetensors file.

        Written atomically (temporary file then ``os.replace``) through
        :func:`kdbirl.io.save_tensors`, with JSON metadata carrying the format
        version. A callable metric is recorded as ``"callable"``; pass it again
        to :meth:`load`.
        """
        tensors = {
            name: getattr(self, name)
            for name in ("train_unique_inputs", "training_rewards", "pair_input_index", "pair_reward_index", "pair_counts")
        }
        if self.expert_inputs is not None:
            tensors["expert_inputs"] = self.expert_inputs
        meta = {
            "state_bandwidth": self._state_bandwidth, "reward_bandwidth": self._reward_bandwidth,
            "state_metric": _metric_name(self._state_metric), "reward_metric": _metric_name(self._reward_metric),
            "memory_budget_bytes": self._memory_budget_bytes, "dtype": str(self.training_rewards.dtype).removeprefix("torch."),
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


def _after_load_state_dict(module: nn.Module, incompatible_keys: Any) -> None:
    """After ``load_state_dict`` the cache may hold another expert set: re-derive it."""
    module._expert_source = None
    if module.expert_log_kernel is not None:
        module._cache_scaled_kernel(module.expert_log_kernel.double())


def _default_dtype(*tensors: Any) -> torch.dtype:
    dtypes = [t.dtype for t in tensors if isinstance(t, Tensor) and t.is_floating_point()]
    if not dtypes:
        return torch.float64
    dtype = dtypes[0]
    for other in dtypes[1:]:
        dtype = torch.promote_types(dtype, other)
    return dtype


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
