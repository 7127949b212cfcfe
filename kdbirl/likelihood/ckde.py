"""The ``CKDELikelihood`` module: construction, the expert cache and the general evaluation path.

The formula and how it is computed are in the package docstring
(:mod:`kdbirl.likelihood`). This module holds the ``nn.Module`` with its buffers,
the reward-independent expert cache (:meth:`CKDELikelihood.set_expert`) and the
general, batched, memory-bounded evaluation (:meth:`CKDELikelihood.forward`,
:meth:`CKDELikelihood.per_pair`). The batched evaluation itself is in
:mod:`kdbirl.likelihood.general_path`, the one-reward fast path beside it in
:mod:`kdbirl.likelihood.fast_path` (both mixed into the class); the numerics of the shifted product in
:mod:`kdbirl.likelihood.kernels`; the file format in :mod:`kdbirl.likelihood.storage`.

Size: about 950 lines, because the expert cache of both densities (the joint's rows, the
conditional's numerator and per-state denominator rows, both densities' leave-one-out rows, the
coverage test with and without an agent and the action prior) and the state kernel's routes (log space,
and linear space with the entries no density can see dropped, dense or by a radius search) are built
here, beside the buffers whose meaning it defines; split off, the cache's rows and the
module's ``per_pair`` / ``load_state_dict`` handling of them would live in two files.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import torch
from scipy.spatial import cKDTree
from torch import Tensor, nn

from kdbirl.likelihood.bandwidth import DEFAULT_BANDWIDTH, _check_bandwidth, _rule_bandwidth
from kdbirl.likelihood.distances import (
    Metric,
    MetricLike,
    _metric_name,
    _prepare,
    _prepared_squared_distance,
    _resolve_metric,
)
from kdbirl.likelihood.fast_path import _FastPath
from kdbirl.likelihood.general_path import _GeneralPath, second_order_exact
from kdbirl.likelihood.kernels import (
    PRUNE_SAFETY,
    PRUNED_LOG_KERNEL,
    RADIUS_ROUTE_SHARE,
    _linear_state_log_kernel,
    _radius_state_log_kernel,
    _log_state_kernel,
    _logsumexp_,
    _reward_blocks,
    _scaled_kernel,
    _scales,
    _segment_logsumexp,
    count_matrix,
    prune_margin_holds,
    _radius_pairs_per_row,
)
from kdbirl.likelihood.pairs import MergedPairs, _check_matrix, _merge_pair_rewards, merge_training_pairs
from kdbirl.likelihood.storage import DATA_BUFFERS, read_likelihood, save_likelihood
from kdbirl.validate import as_tensor, check_int

DEFAULT_MEMORY_BUDGET_BYTES = 256 * 2**20
"""Bound on one call's temporaries (256 MiB)."""
UNCOVERED_LOG_KERNEL = -18.0
"""The conditional likelihood's coverage test: an expert state whose nearest training state has a
state-kernel value below ``exp(-18)`` (more than 6 kernel standard deviations ``sqrt(h)`` away)
is *uncovered*, and each of its pairs scores the action prior instead of the kernel ratio."""
_EXPERT_BUFFERS = ("expert_inputs", "expert_inverse", "expert_weights", "expert_log_kernel", "expert_den_index")
_CHUNK_CAP_BYTES = 64 * 2**20  # bigger chunks gain nothing and each allocation costs fresh pages
_KERNEL_CHUNK_CAP_BYTES = 8 * 2**20  # the state kernel's half-dozen passes over a chunk run from cache
_RADIUS_PAIR_BYTES = 96  # the radius route's temporaries per pair within reach (indices, d^2, order, CSR copy)


class CKDELikelihood(_FastPath, _GeneralPath, nn.Module):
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
        conditional: ``False`` (default): the paper's joint density ``p(s, a | R)``
            (eq. 3). ``True``: the state-conditional action density
            ``p(a | s, R) = sum_j K_s K_a K_r / sum_j K_s K_r``, which scores what
            the expert chose, not where it happened to be (see the package docstring;
            ``docs/calibration.md`` measures both).
        action_dims: how many trailing columns of the inputs encode the action (the
            rest encode the state); needed with ``conditional=True``.
            :meth:`from_training_set` fills it in from the encoding.

    Buffers: ``train_unique_inputs [U, d_x]``, ``training_rewards [K, d_r]``,
    ``pair_input_index``, ``pair_reward_index``, ``pair_counts`` (``[P]``), and
    once :meth:`set_expert` has run, the expert cache ``expert_inputs [n, d_x]``,
    ``expert_inverse [n]``, ``expert_weights [n_u + 1]`` and
    ``expert_log_kernel [rows, K]`` and ``expert_den_index [n_u]`` (plus two derived,
    unsaved buffers of the same size): ``rows = n_u + 1`` for the joint density (the
    last row the normaliser), ``n_u + n_s`` for the conditional one (a numerator row
    per unique expert pair, a denominator row per unique expert state). ``load_state_dict`` adopts the checkpoint's data and
    expert set (their shapes may differ). Hyperparameters (bandwidths,
    metrics) are not in ``state_dict()``; :meth:`save` / :meth:`load` keep
    everything.
    """

    # test hook: reductions with at most this many terms use a plain broadcast logsumexp
    _direct_max_elements = 0
    # test hooks: the pruned state kernel takes the radius route (kernels._radius_state_log_kernel) for at
    # least this many [U, r] entries (below, one dense chunk takes milliseconds) and at most this share within reach
    _radius_min_entries = 2**20
    _radius_route_share = RADIUS_ROUTE_SHARE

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
        conditional: bool = False,
        action_dims: int | None = None,
    ) -> None:
        super().__init__()
        if dtype is None:
            dtype = _default_dtype(train_inputs, train_rewards)
        self._setup(
            _merge_pair_rewards(train_inputs, train_rewards),
            state_bandwidth=state_bandwidth, reward_bandwidth=reward_bandwidth,
            state_metric=state_metric, reward_metric=reward_metric,
            memory_budget_bytes=memory_budget_bytes, dtype=dtype,
            conditional=conditional, action_dims=action_dims,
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
        conditional: bool = False,
        action_dims: int | None = None,
    ) -> None:
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype: got {dtype!r}, expected a floating torch.dtype")
        if not isinstance(conditional, bool):
            raise ValueError(f"conditional: got {conditional!r}, expected True or False")
        d_x = merged.unique_inputs.shape[1]
        if action_dims is not None:
            action_dims = check_int("action_dims", action_dims, minimum=1)
            if action_dims >= d_x:
                raise ValueError(f"action_dims: got {action_dims}, expected fewer than the inputs' {d_x} columns "
                                 "(at least one column must encode the state)")
        elif conditional:
            raise ValueError("action_dims: got None, expected the number of trailing input columns that encode "
                             "the action (needed with conditional=True)")
        self._conditional, self._action_dims = conditional, action_dims
        self._state_metric = _resolve_metric("state_metric", state_metric)
        self._reward_metric = _resolve_metric("reward_metric", reward_metric)
        self.memory_budget_bytes = memory_budget_bytes
        self.encoding = encoding
        self.tempering: dict[int, Any] = {}
        """Calibrated tempering powers by expert-set size ``n``
        (:class:`kdbirl.likelihood.tempering.Tempering`), kept in the file by :meth:`save`."""
        self._expert_source: tuple[Tensor, int] | None = None
        self._expert_leave_out: Tensor | None = None  # the cached set's leave_out (set_expert)
        self._expert_pruned = False  # whether the cached state kernel may have dropped entries (reward_bandwidth)
        self._fast_cache: tuple | None = None
        self.uncovered_states: Tensor | None = None
        """Conditional density: ``[k, d_s]`` the cached expert set's uncovered states (their pairs
        score the action prior, :meth:`action_log_prior`); with ``leave_out``, those uncovered for at least
        one of their pairs' densities. ``None`` before :meth:`set_expert` or for the joint."""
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
        for name in DATA_BUFFERS + _EXPERT_BUFFERS:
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

        from kdbirl.demos import encoding_action_dims

        pairs = training_set.pairs
        inputs = encode_pairs(training_set.model, pairs.states, pairs.actions, encoding)
        merged = merge_training_pairs(inputs, training_set.reward_params, training_set.reward_index)
        if kwargs.get("action_dims") is None:
            kwargs["action_dims"] = encoding_action_dims(training_set.model, encoding)
        return cls.from_merged(merged, encoding=encoding, **kwargs)

    def _resolve_bandwidth(self, name: str, value: Any, merged: MergedPairs | None = None) -> float:
        value = _check_bandwidth(name, value)
        if isinstance(value, float):
            return value
        merged = merged if merged is not None else self.merged_pairs()
        if name == "state_bandwidth":
            return _rule_bandwidth(name, value, merged.unique_inputs, "training inputs", metric=self._state_metric,
                                   counts=merged.input_counts())
        return _rule_bandwidth(name, value, merged.rewards, "distinct training rewards", metric=self._reward_metric)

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
            self._cache_expert(self.expert_inputs, self._expert_leave_out)

    @property
    def reward_bandwidth(self) -> float:
        """``h'`` (variance convention). The expert cache depends on it only through the entries
        it may drop (:func:`~.kernels.prune_margin_holds`): a value for which they may not be
        dropped recomputes a cache that dropped them."""
        return self._reward_bandwidth

    @reward_bandwidth.setter
    def reward_bandwidth(self, value: float | str) -> None:
        self._reward_bandwidth = self._resolve_bandwidth("reward_bandwidth", value)
        if (self.expert_inputs is not None and self._expert_pruned
                and not prune_margin_holds(self._reward_metric, self._reward_bandwidth)):
            self._cache_expert(self.expert_inputs, self._expert_leave_out)

    @property
    def memory_budget_bytes(self) -> int:
        """Bound on the temporaries of one call, in bytes."""
        return self._memory_budget_bytes

    @memory_budget_bytes.setter
    def memory_budget_bytes(self, value: int) -> None:
        self._memory_budget_bytes = check_int("memory_budget_bytes", value, minimum=1)

    @property
    def conditional(self) -> bool:
        """Whether pairs score the state-conditional ``p(a | s, R)`` (else the paper's joint ``p(s, a | R)``)."""
        return self._conditional

    @property
    def action_dims(self) -> int | None:
        """How many trailing input columns encode the action (``None``: not given; joint only)."""
        return self._action_dims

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

    def defining_state(self) -> tuple:
        """All its values depend on but the expert set: training data, hyperparameters (a :mod:`kdbirl.reuse` key)."""
        data = tuple(getattr(self, name) for name in DATA_BUFFERS)
        return data, (self._state_bandwidth, self._reward_bandwidth, self._state_metric, self._reward_metric,
                      self._memory_budget_bytes, self._direct_max_elements, self.encoding,
                      str(self.training_rewards.device), self._conditional, self._action_dims)

    def extra_repr(self) -> str:
        return (
            f"m={self.num_training_pairs}, unique_inputs={self.train_unique_inputs.shape[0]}, "
            f"K={self.num_training_rewards}, d_x={self.input_dim}, d_r={self.reward_dim}, "
            f"h={self._state_bandwidth:g}, h'={self._reward_bandwidth:g}, "
            f"state_metric={_metric_name(self._state_metric)}, reward_metric={_metric_name(self._reward_metric)}"
            + (f", conditional=True, action_dims={self._action_dims}" if self._conditional else "")
        )

    # -- the expert cache ---------------------------------------------------------

    def set_expert(self, expert_inputs: Tensor, *, leave_out: Tensor | None = None) -> None:
        """Cache the reward-independent state kernel of an expert set.

        Args:
            expert_inputs: ``[n, d_x]`` encoded expert pairs (identical rows are merged).
            leave_out: ``[n]`` integers, per pair a training reward (agent) whose pairs its
                density leaves out, or ``-1`` for none: pair ``i`` then scores the CKDE fitted
                without training reward ``leave_out[i]`` (same bandwidths), as if that agent had
                never been in the training set. The tempering calibration uses it to take training
                agents as simulated experts (:func:`kdbirl.likelihood.tempering.calibrate_tempering`).
                Both densities; for the conditional one the refitted CKDE's coverage test and action
                prior too (:meth:`_conditional_leave_out_rows`). ``None``: no pair leaves anything out.
        """
        x = _check_matrix("expert_inputs", expert_inputs, width=self.input_dim, width_of=" (the width of train_inputs)")
        if leave_out is not None:
            leave_out = self._check_leave_out(leave_out, x.shape[0])
        self._cache_expert(x, leave_out)
        self._expert_source = (expert_inputs, expert_inputs._version) if isinstance(expert_inputs, Tensor) else None

    def _check_leave_out(self, leave_out: Any, n: int) -> Tensor:
        K = self.num_training_rewards
        try:
            lo = leave_out if isinstance(leave_out, Tensor) else torch.as_tensor(leave_out)
        except (TypeError, ValueError, RuntimeError, OverflowError):
            raise ValueError(f"leave_out: got {leave_out!r:.80}, expected [{n}] integers (one per expert pair)") from None
        if lo.dtype.is_floating_point or lo.dtype.is_complex or lo.dtype == torch.bool or lo.shape != (n,):
            raise ValueError(f"leave_out: got a {lo.dtype} tensor of shape {tuple(lo.shape)}, expected [{n}] "
                             "integers (one per expert pair)")
        lo = lo.to(dtype=torch.long, device=self.pair_counts.device)
        if n and (int(lo.min()) < -1 or int(lo.max()) >= K):
            raise ValueError(f"leave_out: got values in [{int(lo.min())}, {int(lo.max())}], expected -1 (none) "
                             f"or a training reward index in [0, {K})")
        if K < 2 and bool((lo >= 0).any()):
            raise ValueError(f"leave_out: got a training reward to leave out, expected -1 only with {K} training reward")
        return lo

    @torch.no_grad()
    def _cache_expert(self, x: Tensor, leave_out: Tensor | None = None) -> None:
        ref = self.train_unique_inputs
        x = x.to(device=ref.device, dtype=ref.dtype, copy=True)  # never alias the caller's tensor
        unique, inverse, counts = torch.unique(x, dim=0, return_inverse=True, return_counts=True)
        n_u = unique.shape[0]
        self._expert_pruned = prune_margin_holds(self._reward_metric, self._reward_bandwidth)
        if self._conditional and leave_out is not None:
            log_kernel, weights, den_index, inverse = self._conditional_leave_out_rows(unique, inverse, leave_out)
        elif self._conditional:
            log_kernel, weights, den_index = self._conditional_rows(unique, counts)
        elif leave_out is not None:
            log_kernel, weights, den_index, inverse = self._leave_out_rows(unique, inverse, leave_out)
        else:
            log_kernel = self._state_log_kernel(unique)
            weights = torch.cat([counts, counts.new_tensor([-x.shape[0]])])
            den_index = torch.full((n_u,), n_u, dtype=torch.long, device=ref.device)
        self.expert_inputs = x
        self._expert_leave_out = leave_out
        self.expert_inverse = inverse
        self.expert_weights = weights.to(ref.dtype)
        self.expert_log_kernel = log_kernel.to(ref.dtype)
        self.expert_den_index = den_index
        self._cache_scaled_kernel(log_kernel)

    def _leave_out_rows(self, unique: Tensor, inverse: Tensor,
                        leave_out: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The joint density's cache when pairs leave training rewards out: ``(log_kernel, weights,
        den_index, inverse)``.

        One numerator row per distinct (pair, left-out reward): the pair's state-kernel row
        with that reward's entry ``-inf`` (an empty sum: the reward has no pairs); one
        normaliser row ``log n_k`` per distinct left-out reward, its entry ``-inf`` likewise.
        The state kernel itself is computed once per distinct pair.
        """
        G, near = self._state_log_kernel(unique, nearest=True)  # [n_u + 1, K], the normaliser last
        keys, row_of, row_counts = torch.unique(torch.stack([inverse, leave_out], 1), dim=0, return_inverse=True,
                                                return_counts=True)
        self._unprune_left_out(G, near, keys, lambda redo: self._state_log_kernel(
            unique[redo], normaliser=False, prune=False))
        values, den_of = torch.unique(keys[:, 1], return_inverse=True)
        n_rows, n_den = keys.shape[0], values.shape[0]
        numerators = G[keys[:, 0]]
        normalisers = G[-1:].repeat(n_den, 1)
        drop = keys[:, 1] >= 0
        numerators[torch.nonzero(drop).reshape(-1), keys[drop, 1]] = -math.inf
        left = values >= 0
        normalisers[torch.nonzero(left).reshape(-1), values[left]] = -math.inf
        den_counts = torch.zeros(n_den, dtype=row_counts.dtype, device=G.device).index_add_(0, den_of, row_counts)
        return (torch.cat([numerators, normalisers]), torch.cat([row_counts, -den_counts]), den_of + n_rows, row_of)

    def _unprune_left_out(self, G: Tensor, near: Tensor, keys: Tensor, exact: Callable[[Tensor], Tensor]) -> None:
        """Recompute without pruning the rows of ``G`` (``[r, K]``, rows past ``near``'s ignored) that a
        left-out reward would leave with visible entries dropped; ``keys [rows, 2]`` are (row of ``G``,
        reward left out or -1), ``exact(rows)`` computes those rows unpruned.

        A pruned entry is more than ``-PRUNED_LOG_KERNEL`` below the nearest input's kernel, which may
        belong to the reward left out: where the row's largest other entry is not high enough for the
        entries dropped to stay invisible (:func:`~.kernels.prune_margin_holds`), the row is redone."""
        if not prune_margin_holds(self._reward_metric, self._reward_bandwidth) or G.shape[1] < 2:
            return
        n = near.shape[0]
        best = G[:n].topk(2, dim=1)
        x_of, k_of = keys[:, 0], keys[:, 1]
        other = torch.where(best.indices[x_of, 0] == k_of, best.values[x_of, 1], best.values[x_of, 0])
        slack = -PRUNED_LOG_KERNEL - PRUNE_SAFETY - 2.0 / self._reward_bandwidth
        redo = torch.unique(x_of[(k_of >= 0) & (other < near[x_of] - slack)])
        if redo.numel():
            G[redo] = exact(redo)

    def _conditional_leave_out_rows(self, unique: Tensor, inverse: Tensor,
                                    leave_out: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The conditional density's cache when pairs leave training rewards out: ``(log_kernel,
        weights, den_index, inverse)``, pair ``i`` scoring what the conditional CKDE refitted without
        reward ``leave_out[i]`` scores (:meth:`_conditional_rows` of that fit).

        One numerator row per distinct (pair, left-out reward), one denominator row per distinct
        (state, left-out reward), each its full fit's row with the left-out reward's entry ``-inf``
        (its sums have no terms); both kernels are computed once per distinct pair or state. The
        refit's coverage test sees only the other rewards' inputs: a state whose inputs within
        :data:`UNCOVERED_LOG_KERNEL` all belong to the reward left out is uncovered for that key
        (:meth:`_covered_without`), and its pairs score the refit's action prior (the training
        action frequencies without that reward's pairs, :meth:`_action_log_prior_without`).
        """
        d_s = self.input_dim - self._action_dims
        states, state_of = torch.unique(unique[:, :d_s], dim=0, return_inverse=True)
        keys, row_of, row_counts = torch.unique(torch.stack([inverse, leave_out], 1), dim=0, return_inverse=True,
                                                return_counts=True)
        den_keys, den_of = torch.unique(torch.stack([state_of[keys[:, 0]], keys[:, 1]], 1), dim=0,
                                        return_inverse=True)
        G, near_g = self._state_log_kernel(unique, normaliser=False, nearest=True)
        D, near_d = self._state_log_kernel(states, columns=d_s, normaliser=False, nearest=True)
        self._unprune_left_out(G, near_g, keys, lambda redo: self._state_log_kernel(
            unique[redo], normaliser=False, prune=False))
        self._unprune_left_out(D, near_d, den_keys, lambda redo: self._state_log_kernel(
            states[redo], columns=d_s, normaliser=False, prune=False))
        uncovered = ~self._covered_without(states, D, near_d, den_keys)  # [n_den]
        numerators, denominators = G[keys[:, 0]], D[den_keys[:, 0]]
        at = uncovered[den_of]
        if bool(at.any()):
            numerators[at] = self._action_log_prior_without(unique[keys[at, 0]][:, d_s:], keys[at, 1])[:, None]
            denominators[uncovered] = 0.0
        drop = keys[:, 1] >= 0
        numerators[torch.nonzero(drop).reshape(-1), keys[drop, 1]] = -math.inf
        left = den_keys[:, 1] >= 0
        denominators[torch.nonzero(left).reshape(-1), den_keys[left, 1]] = -math.inf
        self.uncovered_states = torch.unique(states[den_keys[uncovered, 0]], dim=0)
        n_rows = keys.shape[0]
        den_counts = torch.zeros(den_keys.shape[0], dtype=row_counts.dtype, device=G.device).index_add_(
            0, den_of, row_counts)
        return (torch.cat([numerators, denominators]), torch.cat([row_counts, -den_counts]), den_of + n_rows, row_of)

    def _covered_without(self, states: Tensor, D: Tensor, near: Tensor, keys: Tensor) -> Tensor:
        """``[rows]`` whether state ``keys[:, 0]`` (of ``states``) is covered by the training inputs
        of the rewards other than ``keys[:, 1]`` (all of them for -1): the refitted CKDE's coverage test.

        ``D [n_s, K]`` are the states' denominator rows, ``near [n_s]`` the largest log state kernel
        to any training input. A state not covered by all inputs is covered by none of a subset; one
        covered by all is covered without reward ``k`` for sure where another reward ``j`` has
        ``D_sj - log n_j >= UNCOVERED_LOG_KERNEL`` (its sum of ``n_j`` terms bounds its largest term
        from below). Only the rest, keys whose covering inputs may all be reward ``k``'s, take the
        exact test: the largest state kernel to an input that some other reward holds."""
        s_of, k_of = keys[:, 0], keys[:, 1]
        covered = near[s_of] >= UNCOVERED_LOG_KERNEL
        K = D.shape[1]
        check = covered & (k_of >= 0)
        if not bool(check.any()):
            return covered
        totals = torch.zeros(K, dtype=torch.float64, device=D.device).index_add_(
            0, self.pair_reward_index, self.pair_counts.double())
        bound = D - totals.log()[None]  # [n_s, K] lower bounds of each reward's largest term
        best = bound.topk(min(2, K), dim=1)
        other = torch.where(best.indices[s_of, 0] == k_of, best.values[s_of, -1], best.values[s_of, 0])
        exact = torch.nonzero(check & ~(other >= UNCOVERED_LOG_KERNEL)).reshape(-1)
        if exact.numel():
            covered[exact] = self._nearest_without(states[s_of[exact]], k_of[exact]) >= UNCOVERED_LOG_KERNEL
        return covered

    def _nearest_without(self, states: Tensor, left_out: Tensor) -> Tensor:
        """``[r]`` the largest log state kernel from each of ``states [r, d_s]`` to a training input
        that a reward other than ``left_out [r]`` holds (the refitted CKDE's ``nearest``)."""
        d_s = states.shape[1]
        U, K = self.train_unique_inputs.shape[0], self.num_training_rewards
        per_input = torch.zeros(U, dtype=torch.long, device=states.device).index_add_(
            0, self.pair_input_index, torch.ones_like(self.pair_input_index))
        sole = torch.full((U,), -2, dtype=torch.long, device=states.device)  # the one reward holding it, if one
        one = per_input[self.pair_input_index] == 1
        sole[self.pair_input_index[one]] = self.pair_reward_index[one]
        shared = per_input >= 2
        train = self.train_unique_inputs.double()[:, :d_s]
        center = train.mean(0) if self._state_metric == "euclidean" else None
        xs = _prepare(self._state_metric, states.double(), center)
        train = _prepare(self._state_metric, train, center)
        out = torch.empty(states.shape[0], dtype=torch.float64, device=states.device)
        rows = max(1, min(states.shape[0], self._chunk_elements(8, _KERNEL_CHUNK_CAP_BYTES) // (2 * U)))
        coef = -0.5 / self._state_bandwidth
        for r0 in range(0, states.shape[0], rows):
            log_state, row_term = _log_state_kernel(self._state_metric, xs[r0:r0 + rows], train, coef)  # [U, r]
            other = shared[:, None] | (sole[:, None] != left_out[None, r0:r0 + rows])
            top = log_state.masked_fill_(~other, -math.inf).amax(0)
            out[r0:r0 + top.shape[0]] = top if row_term is None else top + row_term
        return out

    def _conditional_rows(self, unique: Tensor, counts: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The conditional density's cache: ``(log_kernel [n_u + n_s, K], weights, den_index [n_u])``.

        Rows ``0..n_u-1`` are the numerators ``G_ik`` (the kernel on the whole input, state and
        action, as the joint density's), rows ``n_u..`` the denominators
        ``D_sk = logsumexp_{u in k}(-d_s(s, s_u)^2 / (2h) + log c_uk)`` on the state columns only,
        one per unique expert state; pair ``i`` scores ``row i - row den_index[i]``. The joint's
        normaliser ``log n_k`` cancels in the ratio, so there is no such row. At an uncovered state
        (:data:`UNCOVERED_LOG_KERNEL`) the pair's numerator row is the constant
        :meth:`action_log_prior` and its state's denominator row 0: the ratio is then exactly the
        action prior, whatever the reward.
        """
        d_s = self.input_dim - self._action_dims
        states, state_of = torch.unique(unique[:, :d_s], dim=0, return_inverse=True)
        n_u, n_s = unique.shape[0], states.shape[0]
        state_counts = torch.zeros(n_s, dtype=counts.dtype, device=counts.device).index_add_(0, state_of, counts)
        numerators = self._state_log_kernel(unique, normaliser=False)
        denominators, nearest = self._state_log_kernel(states, columns=d_s, normaliser=False, nearest=True)
        uncovered = nearest < UNCOVERED_LOG_KERNEL
        if bool(uncovered.any()):
            at = uncovered[state_of]
            numerators[at] = self.action_log_prior(unique[at][:, d_s:])[:, None]
            denominators[uncovered] = 0.0
        self.uncovered_states = states[uncovered]
        log_kernel = torch.cat([numerators, denominators])
        weights = torch.cat([counts, -state_counts])
        return log_kernel, weights, state_of + n_u

    def action_log_prior(self, actions: Tensor) -> Tensor:
        """``[r]`` the conditional likelihood's fallback: ``log(sum_j K_a(a, a_j) / m)`` for action encodings ``[r, d_a]``.

        The training pairs' marginal action density under the same kernel (bandwidth ``h``,
        the state metric on the action columns): for a discrete action encoding and a narrow
        kernel it is the log of the training set's frequency of that action. An uncovered
        expert state's pairs score this (no training pair says what agents do there), a
        finite constant that does not depend on the reward.
        """
        if self._action_dims is None:
            raise ValueError("action_dims: got None, expected the action's columns to be known")
        a = torch.as_tensor(actions, dtype=torch.float64, device=self.pair_counts.device)
        return self._action_log_prior_without(a.reshape(-1, self._action_dims), None)

    def _action_log_prior_without(self, actions: Tensor, left_out: Tensor | None) -> Tensor:
        """:meth:`action_log_prior` of ``actions [r, d_a]``, row ``i`` that of the CKDE refitted without
        training reward ``left_out[i]`` (``-1`` or ``left_out=None``: none): its pairs' counts leave
        the action frequencies, an action only that reward took has none left (adds nothing)."""
        d_s = self.input_dim - self._action_dims
        train = self.train_unique_inputs.double()[:, d_s:]
        acts, act_of = torch.unique(train, dim=0, return_inverse=True)
        pair_act, counts = act_of[self.pair_input_index], self.pair_counts.double()
        act_counts = torch.zeros(acts.shape[0], dtype=torch.float64, device=train.device).index_add_(
            0, pair_act, counts)
        a = actions.to(dtype=torch.float64, device=train.device)
        center = acts.mean(0) if self._state_metric == "euclidean" else None
        sq = _prepared_squared_distance(self._state_metric, _prepare(self._state_metric, a, center),
                                        _prepare(self._state_metric, acts, center))  # [r, A]
        if left_out is None:
            row_counts = act_counts.expand(a.shape[0], -1)
        else:  # [r, A]: the counts less those of each row's left-out reward (a [K + 1, A] table, row -1 zero)
            K = self.num_training_rewards
            by_reward = torch.zeros(K + 1, acts.shape[0], dtype=torch.float64, device=train.device).index_put_(
                (self.pair_reward_index, pair_act), counts, accumulate=True)
            row_counts = (act_counts[None] - by_reward[left_out]).clamp_min_(0.0)
        log_k = sq * (-0.5 / self._state_bandwidth) + row_counts.log()
        return torch.logsumexp(log_k, dim=1) - row_counts.sum(1).log()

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

    def _state_log_kernel(self, expert_unique: Tensor, *, columns: int | None = None, normaliser: bool = True,
                          nearest: bool = False, prune: bool | None = None) -> Tensor | tuple[Tensor, Tensor]:
        """``[n_u + 1, K]`` float64: rows ``G_ik = logsumexp_{u in k}(-d_s(x_i, x_u)^2 / (2h) + log c_uk)``,
        then the row ``log n_k``. Most of a calibration's time at large ``S``: ``[U, r]`` kernel columns
        are gathered into slot-major ``[L, K_b, r]`` blocks (:func:`~.kernels._reward_blocks`) in chunks
        that stay in cache, 5x faster than row-major 64 MiB chunks at l = 64 (``docs/calibration.md``).

        ``columns``: use only the first ``columns`` input columns (the state's, for the conditional
        density's denominators); ``normaliser=False`` leaves out the ``log n_k`` row; ``nearest``
        also returns ``[n_u]`` the largest log state kernel to any training input (coverage).

        ``prune`` (``None``: where :meth:`_prunes_state_kernel` allows): compute it instead by
        :func:`~.kernels._linear_state_log_kernel`, which drops (``-inf``) the entries that no
        density of this likelihood can see (:func:`~.kernels.prune_margin_holds`); every value of the
        likelihood is the same to rounding, 4-6x faster at l = 64 (``docs/calibration.md``)."""
        train = self.train_unique_inputs.double()
        if columns is not None:
            train, expert_unique = train[:, :columns], expert_unique[:, :columns]
        center = train.mean(0) if self._state_metric == "euclidean" else None
        xs = _prepare(self._state_metric, expert_unique.double(), center)
        train = _prepare(self._state_metric, train, center)
        counts = self.pair_counts.double()
        if self._prunes_state_kernel(xs, counts) if prune is None else prune:
            return self._linear_state_log_kernel(xs, train, counts, normaliser, nearest)
        pad_input, pad_log_count, block_reward = _reward_blocks(
            self.pair_input_index, self.pair_reward_index, counts.log())
        n_blocks, slots = pad_input.shape
        slot_major = pad_input.T.reshape(-1)  # slot 0 of every block, then slot 1, ...
        log_count = None if bool((pad_log_count == 0).all()) else pad_log_count.T.reshape(slots, n_blocks, 1)
        n_u, U, K = xs.shape[0], train.shape[0], self.num_training_rewards
        out = torch.empty(n_u + int(normaliser), K, dtype=torch.float64, device=xs.device)
        near = torch.empty(n_u, dtype=torch.float64, device=xs.device) if nearest else None
        rows = max(1, min(n_u, self._chunk_elements(8, _KERNEL_CHUNK_CAP_BYTES) // (U + 2 * slot_major.shape[0])))
        coef = -0.5 / self._state_bandwidth
        for r0 in range(0, n_u, rows):
            log_state, row_term = _log_state_kernel(self._state_metric, xs[r0:r0 + rows], train, coef)  # [U, r]
            if near is not None:
                top = log_state.amax(0)
                near[r0:r0 + top.shape[0]] = top if row_term is None else top + row_term
            blocks = log_state.index_select(0, slot_major).view(slots, n_blocks, -1)
            if log_count is not None:
                blocks.add_(log_count)
            G = _logsumexp_(blocks, dim=0).T  # [r, K_b]
            if block_reward is not None:
                G = _segment_logsumexp(G, block_reward, K)
            out[r0:r0 + G.shape[0]] = G if row_term is None else G.add_(row_term[:, None])
        if normaliser:
            out[n_u] = torch.zeros(K, dtype=torch.float64, device=xs.device).index_add_(
                0, self.pair_reward_index, counts).log_()
        return (out, near) if nearest else out

    def _prunes_state_kernel(self, xs: Tensor, counts: Tensor) -> bool:
        """Whether :meth:`_state_log_kernel` takes the pruned linear-space route: the reward kernel's
        range allows it (:func:`~.kernels.prune_margin_holds`), the counts are whole numbers of at
        least 1 (so a row's largest entry is at least its nearest input's), on the CPU."""
        return (xs.device.type == "cpu" and prune_margin_holds(self._reward_metric, self._reward_bandwidth)
                and bool((counts >= 1).all()) and bool((counts == counts.round()).all()))

    def _linear_state_log_kernel(self, xs: Tensor, train: Tensor, counts: Tensor, normaliser: bool,
                                 nearest: bool) -> Tensor | tuple[Tensor, Tensor]:
        """:meth:`_state_log_kernel` by :func:`~.kernels._linear_state_log_kernel`, in chunks of rows, or
        where the Euclidean kernel reaches few training inputs by :func:`~.kernels._radius_state_log_kernel`
        (the same values to rounding; :meth:`_radius_tree`)."""
        n_u, U, K = xs.shape[0], train.shape[0], self.num_training_rewards
        matrix = count_matrix(self.pair_input_index, self.pair_reward_index, counts, U, K)
        out = torch.empty(n_u + int(normaliser), K, dtype=torch.float64)
        near = torch.empty(n_u, dtype=torch.float64) if nearest else None
        coef = -0.5 / self._state_bandwidth
        tree, per_row = self._radius_tree(xs, train, coef)
        if tree is None:
            rows = max(1, min(n_u, self._chunk_elements(8, _KERNEL_CHUNK_CAP_BYTES) // (U + 2 * K)))
        else:
            rows = max(1, min(n_u, int(self._chunk_elements(_RADIUS_PAIR_BYTES) // max(per_row, 1.0))))
        for r0 in range(0, n_u, rows):
            if tree is not None:
                G, top = _radius_state_log_kernel(xs[r0:r0 + rows], tree, matrix, coef)
            else:
                log_state, row_term = _log_state_kernel(self._state_metric, xs[r0:r0 + rows], train, coef)  # [U, r]
                G, top = _linear_state_log_kernel(log_state, matrix)
                if row_term is not None:
                    G.add_(row_term[:, None])
                    top = top + row_term
            out[r0:r0 + G.shape[0]] = G
            if near is not None:
                near[r0:r0 + top.shape[0]] = top
        if normaliser:
            out[n_u] = torch.zeros(K, dtype=torch.float64).index_add_(0, self.pair_reward_index, counts).log_()
        return (out, near) if nearest else out

    def _radius_tree(self, xs: Tensor, train: Tensor, coef: float) -> tuple[cKDTree | None, float]:
        """``(cKDTree of the prepared training inputs, pairs within reach per row)`` where the radius route
        pays, else ``(None, 0)``: the Euclidean metric, at least ``_radius_min_entries`` kernel entries,
        and at most ``_radius_route_share`` of them within the kernel's reach by a count on a few rows
        (:func:`~.kernels._radius_pairs_per_row`; at l = 64 3 %, at l = 16 most of the grid)."""
        if self._state_metric != "euclidean" or xs.shape[0] * train.shape[0] < self._radius_min_entries:
            return None, 0.0
        tree = cKDTree(train.numpy())
        per_row = _radius_pairs_per_row(xs.numpy(), tree, coef)
        return (tree, per_row) if per_row <= self._radius_route_share * train.shape[0] else (None, 0.0)

    def _chunk_elements(self, itemsize: int, cap: int = 0) -> int:
        """Elements of temporaries one chunk may use: the budget, capped at ``cap`` (default ``_CHUNK_CAP_BYTES``)."""
        return max(1, min(self._memory_budget_bytes, cap or _CHUNK_CAP_BYTES) // itemsize)

    def _use_expert(self, expert_inputs: Tensor | None) -> None:
        if expert_inputs is None:
            if self.expert_log_kernel is None:
                raise ValueError("expert_inputs: got None, but no expert set is cached; call set_expert() first")
            return
        if self._expert_leave_out is not None:  # the cache leaves agents out; these inputs are to score plainly
            self.set_expert(expert_inputs)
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
        elif isinstance(rewards, Tensor) and rewards.ndim == 2 and rewards.requires_grad and torch.is_grad_enabled():
            value = self._many_rewards(rewards)
            if value is not None:
                return value
        return self._general_forward(rewards)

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
        parts = [self._pair_scores(c) for c in self._log_numerators(R)]
        out = parts[0] if len(parts) == 1 else torch.cat(parts)
        return second_order_exact(out[0] if single else out, rewards, self._exact_per_pair)

    @torch.no_grad()
    def set_log_likelihoods(self, rewards: Tensor, weights: Any) -> Tensor:
        """``[B, J]`` weighted sums of the per-pair log densities, ``per_pair(None, rewards) @ weights.T``.

        ``weights`` is a SciPy sparse ``[J, n]`` matrix over the cached expert pairs (in the order
        :meth:`set_expert` got them): the simulated sets of a calibration, each row one set's
        counts. The ``[B, n]`` per-pair scores are never formed: each pair's weight goes to its
        numerator row (+) and its denominator row (-), so each chunk of rewards is one sparse
        product with the rows' log sums (the per-reward constant of :meth:`_log_numerators`
        cancels, every pair carrying +w and -w). The same sums as :meth:`per_pair`'s to rounding;
        about a quarter of the calibration's CKDE time at l = 64 is the scores this skips. On
        another device than the CPU, :meth:`per_pair` and a dense product.

        Args:
            rewards: ``[B, d_r]`` rewards.
            weights: SciPy sparse ``[J, n]``, ``n`` the cached pairs.
        """
        import numpy as np
        import scipy.sparse as sp

        R, _ = self._check_rewards(rewards)
        inverse = self.expert_inverse
        n = inverse.shape[0]
        if weights.ndim != 2 or weights.shape[1] != n:
            raise ValueError(f"weights: got shape {tuple(weights.shape)}, expected [J, {n}] over the cached pairs")
        if R.device.type != "cpu":
            dense = torch.as_tensor(weights.toarray(), dtype=R.dtype, device=R.device)
            return self.per_pair(None, R) @ dense.T
        rows = self.expert_log_kernel.shape[0]
        num = inverse.cpu().numpy()
        den = self.expert_den_index.cpu().numpy()[num]
        signs = np.concatenate([np.ones(n), -np.ones(n)])
        pair = np.concatenate([np.arange(n), np.arange(n)])
        to_rows = sp.csr_matrix((signs, (pair, np.concatenate([num, den]))), shape=(n, rows))
        folded = (sp.csr_matrix(weights, dtype=np.float64) @ to_rows).tocsr()  # [J, rows]
        parts = [torch.from_numpy(np.asarray(folded @ L.double().numpy().T).T.copy()) for L in self._log_numerators(R)]
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def _pair_scores(self, L: Tensor) -> Tensor:
        """``[B, n]`` per-pair log densities from the rows' log sums ``L [B, rows]``: each unique
        pair's numerator row less its denominator row (the normaliser, or its state's)."""
        n_u, inverse = self.expert_den_index.shape[0], self.expert_inverse
        if L.shape[1] == n_u + 1:  # one denominator row (the joint's normaliser): a broadcast, not n_u copies
            scores = L[:, :n_u] - L[:, n_u:]
        else:
            scores = L[:, :n_u] - L[:, self.expert_den_index]
        if inverse.shape[0] == n_u and torch.equal(inverse, torch.arange(n_u, device=inverse.device)):
            return scores  # distinct pairs in sorted order (the calibration's): no gather
        return scores[:, inverse]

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

    # -- storage (the file format lives in kdbirl/likelihood/storage.py) ---------

    def save(self, path: str | Path) -> None:
        """Write the training data, hyperparameters and expert set to a safetensors file.

        Written atomically (temporary file then ``os.replace``) through
        :func:`kdbirl.io.save_tensors`, with JSON metadata carrying the format
        version. A callable metric is recorded as ``"callable"``; pass it again
        to :meth:`load`.
        """
        save_likelihood(self, path)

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
        saved = read_likelihood(path, state_metric=state_metric, reward_metric=reward_metric)
        lik = cls.from_merged(saved.merged, **saved.settings)
        if saved.expert_inputs is not None:
            lik.set_expert(saved.expert_inputs)
        from kdbirl.likelihood.tempering import Tempering  # above this module in the package

        for record in saved.tempering:
            t = Tempering.from_dict(record)
            lik.tempering[t.expert_pairs] = t
        return lik


def _all_finite(t: Tensor) -> bool:
    if t.numel() <= 16:  # one host round trip instead of two kernels (the NUTS path)
        return all(math.isfinite(v) for v in t.detach().reshape(-1).tolist())
    return bool(torch.isfinite(t).all())


def _after_load_state_dict(module: nn.Module, incompatible_keys: Any) -> None:
    """After ``load_state_dict`` the data and the expert set may be others: re-derive what depends on them."""
    module._expert_source = None
    module._expert_leave_out = None  # a cache from a file is scored as it was built
    module._derive_reward_buffers()
    if module.expert_log_kernel is not None and module.expert_den_index is None:
        n_u = module.expert_log_kernel.shape[0] - 1  # a checkpoint from before the index: the joint's rows
        module.expert_den_index = torch.full((n_u,), n_u, dtype=torch.long, device=module.expert_log_kernel.device)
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
