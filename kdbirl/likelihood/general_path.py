"""The general, batched evaluation path of the CKDE likelihood, beside the one-reward fast path.

Any number of rewards, any device and dtype, any metric: the rewards are cut into
chunks that keep one step's temporaries within the module's memory budget (and, when
one reward against all ``K`` training rewards would not fit, the training rewards too,
partial results combined with ``logaddexp``); each chunk is one shifted matrix product
(:mod:`kdbirl.likelihood.kernels`), with entries too small to be accurate recomputed
exactly. These are methods of :class:`~kdbirl.likelihood.CKDELikelihood`, kept in their
own file as a mixin without state of its own: they read the module's buffers
(``training_rewards``, ``expert_log_kernel``, the derived ``_prepared_rewards``,
``_reward_center``, ``_reward_sq_norms``, ``_expert_row_offset``,
``_expert_scaled_kernel_T``) and settings (``_reward_metric``, ``_reward_bandwidth``,
``_memory_budget_bytes``, ``_direct_max_elements``, ``_chunk_elements``).
"""
from __future__ import annotations

from typing import Any, Callable, Iterator

import torch
from torch import Tensor

from kdbirl.likelihood.distances import _DIRECT_MAX_ELEMENTS, _prepare, _prepared_squared_distance
from kdbirl.likelihood.kernels import _has_storage, _KernelChunk, _scaled_kernel, _scales


class _GeneralPath:
    """Batched ``log L`` numerators for :class:`~kdbirl.likelihood.CKDELikelihood` (a mixin)."""

    def _general_forward(self, rewards: Tensor) -> Tensor:
        """:meth:`forward` on the general path, the expert set in place (its second derivatives exact)."""
        R, single = self._check_rewards(rewards)
        parts = [chunk @ self.expert_weights for chunk in self._log_numerators(R)]
        out = parts[0] if len(parts) == 1 else torch.cat(parts)
        return second_order_exact(out[0] if single else out, rewards, self._exact_forward)

    def _exact_forward(self, rewards: Tensor) -> Tensor:
        """:meth:`forward` by broadcast logsumexps (:meth:`_exact_log_numerators`): twice differentiable."""
        R, single = self._check_rewards(rewards)
        out = self._exact_log_numerators(R) @ self.expert_weights
        return out[0] if single else out

    def _exact_per_pair(self, rewards: Tensor) -> Tensor:
        """:meth:`per_pair` by broadcast logsumexps: twice differentiable."""
        R, single = self._check_rewards(rewards)
        out = self._pair_scores(self._exact_log_numerators(R))
        return out[0] if single else out

    def _exact_log_numerators(self, R: Tensor) -> Tensor:
        """``L [B, rows]``, ``L_bi = logsumexp_k(G_ik + lk_k(R_b))``, without the shifted product.

        The product's entries sit near the float maximum (``e^{2 s}``, :func:`~.kernels._scales`),
        so a double backward through it, which squares them, overflows: second derivatives
        come from here instead. Broadcast sums of ``B_c x rows x K`` within the memory budget
        (one reward's rows split further when even that does not fit).
        """
        G = self.expert_log_kernel
        B, (rows, K) = R.shape[0], G.shape
        lk = self._log_reward_kernel(_prepare(self._reward_metric, R, self._reward_center), 0, K)  # [B, K]
        budget = self._chunk_elements(G.element_size())
        if B == 0:
            return lk.new_zeros(0, rows)
        if 3 * rows * K <= budget:  # the sum, its exp and its gradient
            step = budget // (3 * rows * K)
            return torch.cat([torch.logsumexp(lk[b0:b0 + step, None, :] + G, dim=-1) for b0 in range(0, B, step)])
        step = max(1, budget // (3 * K))
        return torch.stack([torch.cat([torch.logsumexp(lk[b, None, :] + G[i0:i0 + step], dim=-1)
                                       for i0 in range(0, rows, step)]) for b in range(B)])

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

        The denominator columns (the cached ``log n_k`` row of the joint density, the
        per-state rows of the conditional one; ``expert_den_index``) give the normalisers.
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
        # without a graph to keep, the log and the offset overwrite the product: two fresh [B_c, rows]
        # buffers fewer (fresh pages; at l = 64 a sixth of the set sums), the same values
        in_place = not scaled.requires_grad and _has_storage(scaled)
        if float(scaled.detach().amin()) >= chunk.threshold:
            return (scaled.log_().add_(chunk.offset) if in_place else scaled.log() + chunk.offset), shift
        underflow = scaled < chunk.threshold
        L = (scaled.clamp_min_(chunk.threshold).log_().add_(chunk.offset) if in_place
             else scaled.clamp_min(chunk.threshold).log() + chunk.offset)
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


def second_order_exact(value: Tensor, rewards: Any, exact: Callable[[Tensor], Tensor]) -> Tensor:
    """``value`` (computed from ``rewards`` with autograd), whose derivatives of the gradient
    come from ``exact(rewards)`` (the same value, twice differentiable); ``value`` itself where
    ``rewards`` needs no gradient."""
    if not (isinstance(rewards, Tensor) and rewards.requires_grad and torch.is_grad_enabled()) \
            or not _has_storage(rewards):
        return value
    return _ExactSecondOrder.apply(value, rewards, exact)


class _ExactSecondOrder(torch.autograd.Function):
    """Identity on ``value``; a backward pass that builds a graph (``create_graph=True``:
    Hessians, Hessian-vector products) differentiates ``exact(rewards)`` instead of the
    graph behind ``value``, which a plain backward (the samplers') follows as before."""

    @staticmethod
    def forward(ctx: Any, value: Tensor, rewards: Tensor, exact: Callable[[Tensor], Tensor]) -> Tensor:
        ctx.exact = exact  # the classic form: 50 us a call cheaper than setup_context's (torch.func skips it)
        ctx.save_for_backward(rewards)
        return value.view_as(value)

    @staticmethod
    def backward(ctx: Any, grad_output: Tensor) -> tuple[Tensor | None, Tensor | None, None]:
        if not torch.is_grad_enabled():
            return grad_output, None, None
        (rewards,) = ctx.saved_tensors
        (grad,) = torch.autograd.grad(ctx.exact(rewards), rewards, grad_output, create_graph=True)
        return None, grad, None
