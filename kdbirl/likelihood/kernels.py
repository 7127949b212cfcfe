"""The log-space numerics of the CKDE likelihood: shifted matrix products and grouped logsumexps.

Pure functions of tensors, used by :class:`kdbirl.likelihood.CKDELikelihood`. The
cached state kernel ``G [n_u + 1, K]`` and the reward kernel ``lk [B, K]`` meet in
``logsumexp_k(G_ik + lk_k)``, computed as a matrix product of ``exp(G - max + s)``
and ``exp(lk - shift + s)`` with the shifts added back after the log (see
:func:`_scales` for why this is accurate and never overflows).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from kdbirl.likelihood.distances import MetricLike, _prepared_squared_distance


class _KernelChunk(NamedTuple):
    """Columns of the cached state kernel, ready for the shifted product (see :func:`_scales`)."""

    G: Tensor  # [r, K_c] log kernel
    offset: Tensor  # [r] row maxima minus 2 s
    scaled_T: Tensor  # [K_c, r] exp(G - max + s), flushed below the floor
    scale: float
    floor: float
    threshold: float


def _has_storage(t: Tensor) -> bool:
    """False for a tensor without storage of its own: a ``torch.func`` transform's wrapper, for
    which the likelihood takes its general path with plain autograd (the fast path's NumPy cannot
    read it, and its and the second-order guard's classic autograd Functions ``torch.func`` refuses).
    True on every device."""
    try:
        t.data_ptr()
    except RuntimeError:
        return False
    return True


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


def _exp_floor(dtype: torch.dtype) -> float:
    """``log(tiny) + 8``: arguments at or above it keep torch's vectorised ``exp`` on its fast path."""
    return math.log(torch.finfo(dtype).tiny) + 8.0


def _logsumexp_(values: Tensor, dim: int = -1) -> Tensor:
    """In-place logsumexp over ``dim`` (``values`` is overwritten); each reduced slice needs one finite entry.

    Terms more than ``-_exp_floor`` (about 700 in float64) below the slice's largest count as
    ``exp(floor)`` instead of their own smaller value: they add at most ``L e^-700`` relative to a sum
    of at least 1, far below float64's resolution. Why: torch's vectorised CPU ``exp`` leaves its
    fast path for every result below the normal range (measured 20-40 ns an element against 1.6 ns),
    and most terms of the state kernel's logsumexps are such (training pairs far from the expert pair).
    """
    top = values.amax(dim, keepdim=True)
    shifted = values.sub_(top).clamp_min_(_exp_floor(values.dtype))
    return shifted.exp_().sum(dim).log_().add_(top.squeeze(dim))


def _log_state_kernel(metric: MetricLike, x: Tensor, train: Tensor, coef: float) -> tuple[Tensor, Tensor | None]:
    """``coef * d_s(u, x)^2`` ``[U, r]`` for prepared points, less a term per ``x`` returned apart (``[r]`` or None).

    For the Euclidean metric the term ``coef |x|^2`` is left out of the
    ``[U, r]`` matrix (one ``addmm`` pass) and added after the reduction over
    ``u``, which it does not depend on. Training inputs run down the rows so that
    gathering them by reward copies whole rows.
    """
    if metric == "euclidean":
        log_state = torch.addmm((coef * train.square().sum(1))[:, None], train, x.T, alpha=-2.0 * coef)
        return log_state, coef * x.square().sum(1)
    return _prepared_squared_distance(metric, x, train).mul_(coef).T.contiguous(), None


BLOCK_COST = 8
"""Slots one more block costs in :func:`_block_slots`'s choice (its share of the per-reward combination)."""


def _block_slots(per_reward: Tensor) -> int:
    """Slots per block for ``per_reward [K]`` combinations per reward: of ``ceil(P / K)`` and the
    powers of two from 8 below it, the one with the fewest padded slots plus :data:`BLOCK_COST` per block."""
    P, K = int(per_reward.sum()), per_reward.shape[0]
    even = -(-P // K)
    candidates = sorted({even} | {2**k for k in range(3, even.bit_length())})

    def cost(slots: int) -> int:
        return int((-(-per_reward // slots)).sum()) * (slots + BLOCK_COST)

    return min(candidates, key=cost)


def _reward_blocks(
    pair_input_index: Tensor, pair_reward_index: Tensor, log_counts: Tensor, slots: int | None = None
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Group the ``P`` (input, reward) combinations by reward into padded blocks.

    Blocks have ``L = slots`` slots (default :func:`_block_slots`); a reward with more
    combinations spans several blocks (combined afterwards by :func:`_segment_logsumexp`).

    Returns:
        ``pad_input [K_b, L]`` (input of each slot), ``pad_log_count [K_b, L]``
        (``log c``, ``-inf`` in padding slots) and ``block_reward [K_b]``, or
        ``None`` when block ``k`` is reward ``k``.
    """
    P, K = pair_reward_index.shape[0], int(pair_reward_index.max()) + 1
    order = torch.argsort(pair_reward_index, stable=True)
    reward = pair_reward_index[order]
    per_reward = torch.bincount(reward, minlength=K)
    slots = _block_slots(per_reward) if slots is None else slots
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
    shifted = (values - seg_max.gather(1, index)).clamp_min_(_exp_floor(values.dtype))  # as _logsumexp_
    total.scatter_add_(1, index, shifted.exp_())
    return total.log_() + seg_max


LINEAR_KERNEL_FLOOR = -700.0
""":func:`_linear_state_log_kernel`: state-kernel terms more than this below the row's largest are
counted as ``e^-700`` (a normal float; subnormal ``exp`` results are 10x slower)."""
PRUNED_LOG_KERNEL = -600.0
""":func:`_linear_state_log_kernel`: entries ``G_ik`` more than this below row ``i``'s largest are
dropped (set to ``-inf``); see :func:`prune_margin_holds` for when that changes no density."""
PRUNE_SAFETY = 40.0
"""How far below a density's largest term, in log units, a dropped term must stay (``e^-40`` is
about ``4e-18``, under float64's resolution)."""


def prune_margin_holds(reward_metric: object, reward_bandwidth: float) -> bool:
    """Whether :func:`_linear_state_log_kernel` may drop the entries it drops for this reward kernel.

    Every density the cache serves is ``logsumexp_k(G_ik + lk_k(R))`` over the training rewards,
    with ``lk_k = -d_r(R, R_k)^2 / (2 h')``. For the cosine distance (``d_r = 1 - cos`` in
    ``[0, 2]``), ``lk`` lies in ``[-2 / h', 0]`` whatever ``R``, so an entry ``G_ik`` more than
    ``-PRUNED_LOG_KERNEL`` below the row's largest contributes less than
    ``e^(2 / h' + PRUNED_LOG_KERNEL)`` relative to that row's largest term at every reward:
    nothing, when ``2 / h' <= -PRUNED_LOG_KERNEL - PRUNE_SAFETY`` (``h' >= 0.0036``). Under the
    Euclidean (or a user's) distance ``lk`` has no such bound, and no entry is dropped.
    """
    return reward_metric == "cosine" and 2.0 / reward_bandwidth <= -PRUNED_LOG_KERNEL - PRUNE_SAFETY


def count_matrix(pair_input_index: Tensor, pair_reward_index: Tensor, counts: Tensor, n_inputs: int,
                 n_rewards: int) -> sp.csr_matrix:
    """``C [K, U]``, ``C_ku`` = the count of training input ``u`` under reward ``k`` (SciPy CSR, float64)."""
    return sp.csr_matrix((counts.detach().cpu().double().numpy(),
                          (pair_reward_index.cpu().numpy(), pair_input_index.cpu().numpy())),
                         shape=(n_rewards, n_inputs))


def _linear_state_log_kernel(log_state: Tensor, counts: sp.csr_matrix) -> tuple[Tensor, Tensor]:
    """``(G [r, K], top [r])`` from ``log_state [U, r]`` (CPU float64, overwritten): ``G_ik``, the
    logsumexp over reward ``k``'s training inputs of ``log_state_ui + log c_uk``, less nothing, and
    ``top_i = max_u log_state_ui``; entries more than ``-PRUNED_LOG_KERNEL`` below ``top_i`` are ``-inf``.

    Each column is shifted by its largest entry and exponentiated once (``U r`` exponentials), and
    the sums over rewards are one sparse product with the count matrix (SciPy's CSR product; torch's
    sparse CSR is as fast but warns that it is a beta). The log-space reduction it replaces takes the
    logsumexp of every (input, reward) combination (``P r`` terms, ``P`` about 3 ``U`` at l = 64, and
    several passes over each). Accuracy: a term more than 700 below ``top_i`` counts as ``e^-700``,
    adding at most ``n_k e^-700`` to a sum; a kept sum is at least ``e^-600``, so it is exact to about
    ``n_k e^-100`` relative. Rows with integer counts (``c >= 1``) have ``max_k G_ik >= top_i``, so a
    dropped entry is more than 600 below its row's largest (:func:`prune_margin_holds`).
    """
    top = log_state.amax(0)
    e = log_state.sub_(top).clamp_min_(LINEAR_KERNEL_FLOOR).exp_()
    sums = torch.from_numpy(np.asarray(counts @ e.numpy()))  # [K, r]
    G = sums.log_().T
    return G.masked_fill_(G < PRUNED_LOG_KERNEL, -math.inf).add_(top[:, None]), top


RADIUS_ROUTE_SHARE = 0.05
"""The radius route (:func:`_radius_state_log_kernel`) is taken where the Euclidean kernel's reach
covers at most this share of the ``[U, r]`` (training input, row) entries. Measured at l = 64 (3888 rows,
11564 training inputs, 3.3 % within reach): about 90 ns a pair within reach against 7 ns an entry for the
dense route, so it pays below about 8 %; a margin is left for the count's sampling error."""
RADIUS_GROUP_SPREAD = 1.1
""":func:`_radius_state_log_kernel` searches rows in groups whose largest radius is at most this
times their smallest (a row far from every training input has a wide radius; searching the others
with it would find pairs only to floor them)."""
RADIUS_SAMPLE_ROWS = 64
"""Rows :func:`_radius_pairs_per_row` counts on."""


def _kernel_reach(coef: float) -> float:
    """``d^2 - d_min^2`` below which a term of ``exp(coef d^2)`` is within ``-LINEAR_KERNEL_FLOOR`` of its row's largest."""
    return LINEAR_KERNEL_FLOOR / coef


def _radius_pairs_per_row(x: np.ndarray, tree: cKDTree, coef: float, sample: int = RADIUS_SAMPLE_ROWS) -> float:
    """Mean number of training inputs (``tree``'s points) within the pruned kernel's reach of a row of
    ``x [r, d]`` (prepared Euclidean points, ``coef = -1 / (2 h)``), counted on ``sample`` evenly
    spaced rows: what :func:`_radius_state_log_kernel` would find, for the choice of route."""
    rows = x[np.unique(np.linspace(0, x.shape[0] - 1, min(sample, x.shape[0])).astype(np.int64))]
    nearest, _ = tree.query(rows, k=1)
    found = tree.query_ball_point(rows, np.sqrt(nearest * nearest + _kernel_reach(coef)), return_length=True)
    return float(np.mean(found))


def _radius_pairs(x: np.ndarray, tree: cKDTree, sq_nearest: np.ndarray, reach: float) -> tuple[np.ndarray, ...]:
    """``(row, input, d^2)`` of every (row of ``x``, training input) pair within ``sqrt(d_min^2 + reach)``
    of the row (and some just beyond it: rows are searched in groups, see :data:`RADIUS_GROUP_SPREAD`)."""
    radius = np.sqrt(sq_nearest + reach)
    order = np.argsort(radius, kind="stable")
    ascending = radius[order]
    ends = []
    start = 0
    while start < order.shape[0]:
        start = int(np.searchsorted(ascending, ascending[start] * RADIUS_GROUP_SPREAD, side="right"))
        ends.append(start)
    parts, start = [], 0
    for end in ends:
        group = None if (start, end) == (0, x.shape[0]) else order[start:end]
        found = cKDTree(x if group is None else x[group]).sparse_distance_matrix(
            tree, float(radius[order[end - 1]]), output_type="ndarray")
        row = found["i"].astype(np.int32) if group is None else group[found["i"]].astype(np.int32)
        parts.append((row, found["j"], found["v"] * found["v"]))
        start = end
    if len(parts) == 1:
        return parts[0]
    return tuple(np.concatenate(p) for p in zip(*parts))


def _radius_state_log_kernel(x: Tensor, tree: cKDTree, counts: sp.csr_matrix, coef: float) -> tuple[Tensor, Tensor]:
    """``(G [r, K], top [r])`` of :func:`_linear_state_log_kernel` for the Euclidean metric, the row term
    included (``top_i = coef d_min,i^2``), from the training inputs within the kernel's reach only.

    ``x [r, d]``: prepared (centred) rows, CPU float64; ``tree``: a ``cKDTree`` of the prepared
    training inputs; ``coef = -1 / (2 h)``. A term more than ``-LINEAR_KERNEL_FLOOR`` below its row's
    largest lies beyond ``d^2 = d_min^2 + LINEAR_KERNEL_FLOOR / coef``: a radius search finds the pairs
    within it (``cKDTree.sparse_distance_matrix``), their ``exp(coef (d^2 - d_min^2))`` (floored at
    ``e^-700`` as the dense route floors) form a sparse ``[U, r]`` matrix, and the sums over each reward's
    inputs are its product with the count matrix. The terms the search leaves out are the ones the dense
    route counts as ``e^-700``: a kept sum (at least ``e^-600``) moves by at most ``n_k e^-100`` relative,
    and only a sum within that of the ``PRUNED_LOG_KERNEL`` threshold can land on the other side of it.
    Written by hand because no library computes a pruned Gaussian-kernel sum per (row, group of
    training points): SciPy gives the pairs within a radius and the sparse product, not this
    reduction; at l = 64 (3 % of the entries within reach) it takes 0.13 s against 0.3 s.
    """
    x_np = x.numpy()
    nearest, _ = tree.query(x_np, k=1)
    sq_nearest = nearest * nearest
    row, inp, arg = _radius_pairs(x_np, tree, sq_nearest, _kernel_reach(coef))
    arg -= sq_nearest[row]
    arg *= coef
    values = np.exp(np.maximum(arg, LINEAR_KERNEL_FLOOR, out=arg), out=arg)
    n_inputs, r = counts.shape[1], x_np.shape[0]
    # CSR rows by training input: a counting sort (NumPy's stable sort is a radix sort for 16-bit keys)
    key = inp.astype(np.uint16) if n_inputs <= 2**16 else inp
    order = np.argsort(key, kind="stable")
    indptr = np.zeros(n_inputs + 1, dtype=np.int32 if values.shape[0] < 2**31 else np.int64)
    np.cumsum(np.bincount(inp, minlength=n_inputs), out=indptr[1:])
    kernel = sp.csr_matrix((values[order], row[order], indptr), shape=(n_inputs, r))
    sums = torch.from_numpy(np.asarray((counts @ kernel).toarray()))  # [K, r]
    G = sums.log_().T
    top = torch.from_numpy(sq_nearest * coef)
    return G.masked_fill_(G < PRUNED_LOG_KERNEL, -math.inf).add_(top[:, None]), top
