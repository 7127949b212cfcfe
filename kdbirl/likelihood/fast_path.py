"""The one-reward fast path of the CKDE likelihood, beside the general one in :mod:`.ckde`.

Why it exists: NUTS and HMC evaluate the likelihood for one reward at a time, thousands
of times per chain. For one reward the general path's arithmetic is tiny, and its dozen
small tensor operations (prepare, kernel factor, product, log, weights) and their
autograd nodes cost several times that arithmetic in dispatch overhead alone. This path
computes exactly the same quantities (the same scaled product with the cached
state-kernel factor, the same shifts and clamps) in NumPy on the module's buffers, and
chains the gradient by hand into a single autograd node. Where it does not apply (other
devices or dtypes, a callable reward metric, the training rewards split into chunks, a
product entry that needs the exact recomputation) it answers ``None`` and the general
path runs, so both always agree to rounding error; ``tests/test_likelihood.py`` pins that.

Samplers that move many chains at once (:mod:`kdbirl.samplers`) ask for a batch of rewards with
the gradient. There the general path's forward pass is cheap but its autograd backward costs three
to four times the forward (measured at B = 64 to 1024, ``docs/bench_inference.md``), so
:meth:`_FastPath._many_rewards` takes the general path's own reward factor and shifted product for
the value and writes the same closed-form gradient out for the whole batch, with no autograd graph.

The gradient. With ``P_ik = softmax_k(G_ik + lk_k)`` the derivative of ``log L`` in the
reward kernel is ``g_k = sum_i w_i P_ik = f_k (S (w / s))_k`` for the factor
``f = exp(lk - shift + s)``, the cached ``S = exp(G - max + s)^T`` and the product
``s = f S``; then ``d lk_k / d cos_k = 2 coef (cos_k - 1)`` (cosine, through the unit
vector ``R / max(|R|, eps)``) or ``d lk_k / d R = 2 coef (R - R_k)`` (Euclidean), with
``coef = -1 / (2 h')``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from kdbirl.likelihood.distances import _DIRECT_MAX_ELEMENTS, COSINE_NORM_EPS, METRICS, MetricLike, _prepare
from kdbirl.likelihood.kernels import _has_storage, _KernelChunk


@dataclass(frozen=True, eq=False)
class SingleRewardArrays:
    """NumPy views of the module's buffers that the one-reward path reads (no copies).

    Built by :meth:`from_buffers`; valid while the buffers and settings they were read
    from stay (:class:`~kdbirl.likelihood.CKDELikelihood` keys its cache on them).
    """

    metric: str
    """``"cosine"`` or ``"euclidean"`` (the reward metric)."""
    training_rewards: np.ndarray
    """``[K, d_r]`` prepared training rewards (unit rows, or centred for Euclidean)."""
    scaled_kernel_T: np.ndarray
    """``[K, n_u + 1]`` the cached factor ``S = exp(G - max + s)^T``."""
    offset: np.ndarray
    """``[n_u + 1]`` row maxima of ``G`` minus ``2 s``."""
    expert_weights: np.ndarray
    """``[n_u + 1]`` expert multiplicities, then ``-n`` for the normaliser row."""
    reward_center: np.ndarray | None
    """``[d_r]`` the centre subtracted from Euclidean rewards (``None`` for cosine)."""
    coef: float
    """``-1 / (2 h')``."""
    scale: float
    """``s`` of :func:`kdbirl.likelihood.kernels._scales`."""
    floor: float
    """Lower clamp of the factor's exponent."""
    threshold: float
    """Products below this need the exact recomputation: the path answers ``None``."""

    @classmethod
    def from_buffers(
        cls,
        *,
        reward_metric: MetricLike,
        prepared_rewards: Tensor,
        chunk: _KernelChunk,
        expert_weights: Tensor,
        reward_center: Tensor | None,
        reward_bandwidth: float,
    ) -> SingleRewardArrays | None:
        """The arrays, or ``None`` where the path does not apply to these buffers.

        Applies to the built-in reward metrics and float64/float32 CPU buffers; for the
        Euclidean metric only while ``K d_r`` is small enough that the general path
        would take the broadcast distance too (so that both round alike).
        """
        K, d = prepared_rewards.shape
        if (prepared_rewards.device.type != "cpu" or prepared_rewards.dtype not in (torch.float64, torch.float32)
                or reward_metric not in METRICS or (reward_metric == "euclidean" and K * d > _DIRECT_MAX_ELEMENTS)):
            return None
        return cls(
            metric=str(reward_metric), training_rewards=prepared_rewards.numpy(),
            scaled_kernel_T=chunk.scaled_T.numpy(), offset=chunk.offset.numpy(),
            expert_weights=expert_weights.numpy(),
            reward_center=None if reward_center is None else reward_center.numpy(),
            coef=-0.5 / reward_bandwidth, scale=chunk.scale, floor=chunk.floor, threshold=chunk.threshold,
        )


class _FastPath:
    """The one-reward dispatch of :class:`~kdbirl.likelihood.CKDELikelihood` (a mixin).

    Reads the module's buffers and settings and keeps one cache, ``_fast_cache``
    (``(key, arrays)``), which the module initialises to ``None``.
    """

    def _single_reward(self, rewards: Tensor) -> Tensor | None:
        """``log L(R)`` for one CPU reward ``[d_r]`` by :func:`single_reward_loglik`, or ``None`` (general path).

        Applies where :meth:`SingleRewardArrays.from_buffers` does, for a reward of
        the buffers' dtype, when one chunk covers all ``K`` training rewards and the
        broadcast test hook is off; ``None`` also when a product entry needs the exact
        recomputation.
        """
        if rewards.dtype != self.training_rewards.dtype or rewards.device.type != "cpu" or not _has_storage(rewards):
            return None
        arrays = self._fast_arrays()
        return None if arrays is None else single_reward_loglik(arrays, rewards, exact=self._exact_forward)

    def _many_rewards(self, rewards: Tensor) -> Tensor | None:
        """``log L [B]`` for rewards ``[B, d_r]`` that require a gradient, the gradient in closed form; or ``None``.

        Applies where the general path makes one shifted product for the whole batch
        (a built-in reward metric, all ``B`` rewards and ``K`` training rewards in one
        chunk within the memory budget, the broadcast test hook off) and the rewards
        have the buffers' dtype and device; ``None`` also for a non-finite reward (the
        general path raises) or a product entry that needs the exact recomputation.
        The value is the general path's to rounding (the same factor and product).
        """
        ref = self.training_rewards
        B, K = rewards.shape[0], ref.shape[0]
        if (B == 0 or self._reward_metric not in METRICS or self._expert_scaled_kernel_T is None
                or self._direct_max_elements > 0 or rewards.dtype != ref.dtype or rewards.device != ref.device
                or self._plan(B) != (B, K)):
            return None
        R = rewards.detach()
        if not _has_storage(R) or not bool(torch.isfinite(R).all()):
            return None
        chunk = self._cached_chunk()
        Rp = _prepare(self._reward_metric, R, self._reward_center)
        factor, shift = self._reward_factor(Rp, 0, chunk)  # [B, K]
        scaled = factor @ chunk.scaled_T  # [B, n_u + 1]
        if float(scaled.amin()) < chunk.threshold:
            return None
        w = self.expert_weights
        value = (scaled.log() + chunk.offset) @ w
        g = ((w / scaled) @ chunk.scaled_T.T) * factor  # d log L / d lk_k, [B, K]
        if shift is not None:  # entries clamped at the floor do not move
            g = g * (factor > math.exp(chunk.floor))
        train, coef = self._prepared_rewards, -0.5 / self._reward_bandwidth
        if self._reward_metric == "cosine":
            cos_minus_one = torch.addmm(Rp.new_full((), -1.0), Rp, train.T)
            g_unit = ((g * cos_minus_one) @ train) * (2.0 * coef)  # d log L / d unit vector, [B, d_r]
            norm = torch.linalg.vector_norm(R, dim=1, keepdim=True)
            tangent = g_unit - (g_unit * Rp).sum(1, keepdim=True) * Rp
            grad = torch.where(norm < COSINE_NORM_EPS, g_unit, tangent) / norm.clamp_min(COSINE_NORM_EPS)
        else:  # lk_k = coef |Rp - R_k|^2 up to a per-reward constant, which log L does not see
            grad = (g.sum(1, keepdim=True) * Rp - g @ train) * (2.0 * coef)
        return _ClosedFormLogLik.apply(rewards, value, grad, self._exact_forward)

    def _fast_arrays(self) -> SingleRewardArrays | None:
        """The fast path's arrays, cached while the buffers and settings they depend on stay."""
        key = (self._expert_scaled_kernel_T, self._prepared_rewards, self.expert_weights, self._reward_center,
               self._reward_bandwidth, self._memory_budget_bytes, self._direct_max_elements)
        cached = self._fast_cache
        if cached is None or not all(a is b for a, b in zip(cached[0], key)):
            self._fast_cache = cached = (key, self._build_fast_arrays())
        return cached[1]

    def _build_fast_arrays(self) -> SingleRewardArrays | None:
        if (self._expert_scaled_kernel_T is None or self._direct_max_elements > 0
                or self._plan(1)[1] != self.num_training_rewards):
            return None
        return SingleRewardArrays.from_buffers(
            reward_metric=self._reward_metric, prepared_rewards=self._prepared_rewards, chunk=self._cached_chunk(),
            expert_weights=self.expert_weights, reward_center=self._reward_center,
            reward_bandwidth=self._reward_bandwidth)


def single_reward_loglik(arrays: SingleRewardArrays, rewards: Tensor,
                         exact: Callable[[Tensor], Tensor] | None = None) -> Tensor | None:
    """``log L(R)`` for one reward ``[d_r]`` (CPU, the buffers' dtype), or ``None``.

    ``None`` when a product entry is below ``arrays.threshold`` (the general path then
    recomputes it exactly) or the reward is not finite (the general path raises).
    ``exact``: the same value, twice differentiable, for derivatives of the gradient
    (see :class:`_ClosedFormLogLik`); without it they raise.

    Returns:
        A scalar tensor; differentiable in ``rewards`` when it requires grad.
    """
    R = rewards.detach().numpy()
    if not math.isfinite(float(R.sum())):
        return None
    train, S, coef = arrays.training_rewards, arrays.scaled_kernel_T, arrays.coef
    scale, floor = arrays.scale, arrays.floor
    live = None
    if arrays.metric == "cosine":
        norm = math.sqrt(float(R @ R))
        nc = norm if norm >= COSINE_NORM_EPS else COSINE_NORM_EPS
        unit = R / nc
        cm1 = train @ unit - 1.0
        if -4.0 * coef <= scale - floor:  # lk in [-2 / h', 0] fits the float range: no shift
            factor = np.exp(coef * (cm1 * cm1) + scale)
        else:  # as the general path: shift by the largest lk, clamp at the floor
            sq = cm1 * cm1
            arg = coef * (sq - sq.min()) + scale
            live = arg >= floor
            factor = np.exp(np.maximum(arg, floor))
    else:
        diff = (R - arrays.reward_center) - train  # [K, d]
        sq = np.einsum("kd,kd->k", diff, diff)
        arg = coef * (sq - sq.min()) + scale
        live = arg >= floor
        factor = np.exp(np.maximum(arg, floor))
    scaled = factor @ S  # [n_u + 1]
    if float(scaled.min()) < arrays.threshold:
        return None
    w = arrays.expert_weights
    value = torch.from_numpy(np.asarray((np.log(scaled) + arrays.offset) @ w))
    if not (rewards.requires_grad and torch.is_grad_enabled()):
        return value
    g = (S @ (w / scaled)) * factor  # d log L / d lk_k
    if live is not None:
        g = np.where(live, g, 0.0)
    if arrays.metric == "cosine":
        g_unit = (g * cm1) @ train * (2.0 * coef)
        grad = g_unit / nc if norm < COSINE_NORM_EPS else (g_unit - (g_unit @ unit) * unit) / nc
    else:
        grad = (g @ diff) * (2.0 * coef)
    return _ClosedFormLogLik.apply(rewards, value, torch.from_numpy(np.asarray(grad, dtype=R.dtype)), exact)


class _ClosedFormLogLik(torch.autograd.Function):
    """A value with a precomputed gradient: ``apply(R, value, grad, exact)`` is ``value`` with ``d value / dR = grad``.

    ``R [d_r]`` with a scalar value, or ``R [B, d_r]`` with ``value [B]`` (one reward per row).
    The precomputed gradient is a constant: a backward pass that builds a graph
    (``create_graph=True``: Hessians, Hessian-vector products) instead differentiates
    ``exact(R)``, the same value through autograd, so second derivatives are right
    rather than silently zero.
    """

    @staticmethod
    def forward(ctx: Any, R: Tensor, value: Tensor, grad: Tensor, exact: Callable[[Tensor], Tensor] | None) -> Tensor:
        # the classic form: a setup_context one (which torch.func needs) costs 35-50 us more per call,
        # half the NUTS path's time; under torch.func transforms the general path runs instead (_has_storage)
        ctx.grad = grad  # not differentiated: no need for save_for_backward
        ctx.exact = exact
        ctx.save_for_backward(R)
        return value

    @staticmethod
    def backward(ctx: Any, grad_output: Tensor) -> tuple[Tensor, None, None, None]:
        if not torch.is_grad_enabled():  # a plain backward (what the samplers run)
            return grad_output.unsqueeze(-1) * ctx.grad, None, None, None
        if ctx.exact is None:
            raise RuntimeError("the CKDE fast path's gradient is not differentiable here; "
                               "evaluate the likelihood on the general path for second derivatives")
        (R,) = ctx.saved_tensors
        (grad,) = torch.autograd.grad(ctx.exact(R), R, grad_output, create_graph=True)
        return grad, None, None, None
