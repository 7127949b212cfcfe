"""What every population sampler shares: the target in unconstrained space and the checks.

A sampler here takes a batched log-likelihood ``f(theta [B, d]) -> [B]`` and a
prior (a torch distribution over ``[d]`` with a support) and works on
``u = T^{-1}(theta)`` in ``R^d``, where ``T`` maps the real line onto the prior's
support:

- a uniform box ``[low, high]`` (``Independent(Uniform)``, the paper's prior):
  ``theta = low + (high - low) sigmoid(u)``, the transform Pyro uses, so the
  chains live where Pyro's NUTS chains live. The uniform density and the
  Jacobian's ``log(high - low)`` cancel, leaving
  ``log p(u) = log L(theta) + sum(log sigmoid(u) + log sigmoid(-u))``;
- any other support: ``torch.distributions.biject_to(prior.support)`` (the
  identity for a Gaussian), with
  ``log p(u) = log L(theta) + log prior(theta) + log |d theta / d u|``.

Nothing here knows about rewards: BIRL's or a user's likelihood can use the
samplers as KD-BIRL's CKDE does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor
from torch.distributions import Distribution, Independent, Uniform, biject_to


LogDensity = Callable[[Tensor], Tensor]
"""``theta [B, d] -> [B]``: a batched log-likelihood (differentiable for gradient-based moves)."""


@dataclass(frozen=True)
class Evaluation:
    """The tempered target's parts at a batch of unconstrained points.

    Non-finite points or values become ``-inf`` with zero gradient, so a
    sampler can treat them as rejected (divergent) proposals without testing.
    """

    log_prior: Tensor
    """``[B]`` log density of ``u`` under the prior pushed to unconstrained space (Jacobian included)."""
    log_likelihood: Tensor
    """``[B]`` log-likelihood of ``theta = T(u)``."""
    grad_log_prior: Tensor | None = None
    """``[B, d]`` gradient of ``log_prior`` with respect to ``u`` (``None`` when not asked for)."""
    grad_log_likelihood: Tensor | None = None
    """``[B, d]`` gradient of ``log_likelihood`` with respect to ``u`` (``None`` when not asked for)."""

    def log_target(self, beta: float = 1.0) -> Tensor:
        """``[B]`` log density of the tempered target ``prior * L^beta`` (``-inf`` where undefined)."""
        out = torch.add(self.log_prior, self.log_likelihood, alpha=beta) if beta != 0.0 else self.log_prior.clone()
        return out.nan_to_num(nan=-math.inf, posinf=-math.inf)

    def grad_log_target(self, beta: float = 1.0) -> Tensor:
        """``[B, d]`` gradient of :meth:`log_target`."""
        if self.grad_log_prior is None or self.grad_log_likelihood is None:
            raise RuntimeError("this evaluation was made without gradients")
        return torch.add(self.grad_log_prior, self.grad_log_likelihood, alpha=beta)

    def index(self, idx: Tensor) -> Evaluation:
        """The points ``idx [B']`` (with repeats, as resampling needs)."""
        return Evaluation(*(None if t is None else t[idx] for t in self._parts()))

    def where(self, keep: Tensor, other: Evaluation) -> Evaluation:
        """Per point, this evaluation where ``keep [B]`` is true, else ``other``'s (gradients kept only if both have them)."""
        def pick(a: Tensor | None, b: Tensor | None) -> Tensor | None:
            if a is None or b is None:
                return None
            return torch.where(keep.reshape(-1, *([1] * (a.ndim - 1))), a, b)

        return Evaluation(*(pick(a, b) for a, b in zip(self._parts(), other._parts())))

    def _parts(self) -> tuple[Tensor | None, ...]:
        return self.log_prior, self.log_likelihood, self.grad_log_prior, self.grad_log_likelihood


class UnconstrainedTarget:
    """``prior(theta) L(theta)`` seen from unconstrained space ``u = T^{-1}(theta)``.

    Args:
        log_likelihood: ``theta [B, d] -> [B]``.
        prior: a torch distribution with ``event_shape == (d,)`` and a support
            that ``torch.distributions.biject_to`` knows.

    Attributes:
        dim: ``d``.
        dtype: the prior's floating dtype.
        evaluations: batched likelihood calls made so far (one per gradient
            step of every chain at once).
    """

    def __init__(self, log_likelihood: LogDensity, prior: Distribution) -> None:
        if not callable(log_likelihood):
            raise ValueError(f"log_density: got {type(log_likelihood).__name__}, expected a callable [B, d] -> [B]")
        if not isinstance(prior, Distribution) or len(prior.event_shape) != 1:
            shape = getattr(prior, "event_shape", None)
            raise ValueError(f"prior: got {type(prior).__name__} with event shape {shape}, expected a torch "
                             "distribution over [d] vectors")
        self.log_likelihood_fn, self.prior = log_likelihood, prior
        self.dim = int(prior.event_shape[0])
        self.box = _uniform_box(prior)
        self.transform = None if self.box is not None else biject_to(prior.support)
        self.dtype = self.box[0].dtype if self.box is not None else prior.mean.dtype
        self.evaluations = 0

    def constrain(self, u: Tensor) -> Tensor:
        """``theta = T(u)``, ``[..., d] -> [..., d]``."""
        if self.box is not None:
            low, width = self.box
            return torch.addcmul(low, width, torch.sigmoid(u))
        return self.transform(u)

    def unconstrain(self, theta: Tensor) -> Tensor:
        """``u = T^{-1}(theta)``; box faces map to large finite ``|u|``."""
        if self.box is not None:
            low, width = self.box
            p = ((theta - low) / width).clamp(1e-12, 1 - 1e-12)
            return torch.logit(p)
        return self.transform.inv(theta)

    def sample_prior(self, n: int, generator: torch.Generator) -> Tensor:
        """``[n, d]`` unconstrained draws from the prior, reproducible from ``generator``."""
        if self.box is not None:
            p = torch.rand(n, self.dim, dtype=self.dtype, generator=generator).clamp(1e-12, 1 - 1e-12)
            return torch.logit(p)
        # torch distributions take no generator: seed a forked global stream from ours
        seed = int(torch.randint(0, 2**62, (), generator=generator))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            theta = self.prior.sample((n,)).to(self.dtype)
        return self.unconstrain(theta)

    def evaluate(self, u: Tensor, *, grad: bool = False) -> Evaluation:
        """Log prior (in ``u``) and log-likelihood at ``u [B, d]``, with gradients if asked.

        One call of the log-likelihood for the whole batch (and one backward pass).
        Samplers call this once per leapfrog step, so the common case (every point
        and value finite) takes one host check and no masking; only a batch with a
        non-finite point, value or gradient pays for the per-point repair.
        """
        u = u.detach()
        finite = torch.isfinite(u).all(-1)
        all_finite = bool(finite.all())
        if not all_finite:
            u = torch.where(finite[:, None], u, torch.zeros_like(u))
        if self.box is not None:
            log_prior, g_prior, log_lik, g_lik = self._evaluate_box(u, grad)
        else:
            log_prior, g_prior, log_lik, g_lik = self._evaluate_general(u, grad)
        self.evaluations += 1
        # one reduction sees every non-finite value: NaN and +-inf propagate through the sum
        probe = log_lik + log_prior if not grad else log_lik + log_prior + (g_lik + g_prior).sum(-1)
        if all_finite and bool(torch.isfinite(probe).all()):
            return Evaluation(log_prior, log_lik, g_prior, g_lik)
        ok = finite & torch.isfinite(log_lik) & torch.isfinite(log_prior)
        if grad:
            ok &= torch.isfinite(g_lik).all(-1) & torch.isfinite(g_prior).all(-1)
            g_prior = torch.where(ok[:, None], g_prior, 0.0)
            g_lik = torch.where(ok[:, None], g_lik, 0.0)
        return Evaluation(torch.where(ok, log_prior, -math.inf), torch.where(ok, log_lik, -math.inf), g_prior, g_lik)

    def _call(self, theta: Tensor, grad: bool) -> tuple[Tensor, Tensor | None]:
        """``log L [B]`` and its gradient with respect to ``theta [B, d]``."""
        with torch.enable_grad() if grad else torch.no_grad():
            theta = theta.detach().requires_grad_(grad)
            log_lik = self.log_likelihood_fn(theta)
            if log_lik.shape != theta.shape[:1]:
                raise ValueError(f"log_density: returned shape {tuple(log_lik.shape)} for a batch of "
                                 f"{tuple(theta.shape)}, expected {tuple(theta.shape[:1])}")
            if not grad:
                return log_lik.to(self.dtype), None
            g, = torch.autograd.grad(log_lik.sum(), theta, allow_unused=True)
        return log_lik.detach().to(self.dtype), torch.zeros_like(theta) if g is None else g.to(self.dtype)

    def _evaluate_box(self, u: Tensor, grad: bool):
        # the transform's derivatives in closed form: one backward pass, through the likelihood only
        # log sigmoid(-u) = log sigmoid(u) - u; d theta / d u = width s (1 - s); d log_prior / d u = 1 - 2 s
        low, width = self.box
        s = torch.sigmoid(u)
        log_lik, g_theta = self._call(torch.addcmul(low, width, s), grad)
        log_prior = torch.nn.functional.logsigmoid(u).mul_(2.0).sub_(u).sum(-1)
        if not grad:
            return log_prior, None, log_lik, None
        return log_prior, torch.rsub(s, 1.0, alpha=2.0), log_lik, g_theta * torch.addcmul(s, s, s, value=-1.0) * width

    def _evaluate_general(self, u: Tensor, grad: bool):
        with torch.enable_grad() if grad else torch.no_grad():
            u = u.requires_grad_(grad)
            theta = self.transform(u)
            log_prior = self._log_prior(u, theta)
            log_lik, g_theta = self._call(theta, grad)
            if not grad:
                return log_prior, None, log_lik, None
            g_prior, = torch.autograd.grad(log_prior.sum(), u, retain_graph=True)
            # chain rule through the transform (a vector-Jacobian product, so any bijection works)
            g_lik, = torch.autograd.grad(theta, u, grad_outputs=g_theta.nan_to_num(0.0))
        return log_prior.detach(), g_prior, log_lik, g_lik

    def _log_prior(self, u: Tensor, theta: Tensor) -> Tensor:
        """``log prior(theta) + log |d theta / d u|`` ``[B]``; ``-inf`` where ``theta = T(u)`` rounds out of
        the support (``exp(u)`` underflows to 0 below ``u = -745``), which the prior's own argument
        validation would raise for: such a point is rejected like any other of density zero."""
        inside = self.prior.support.check(theta)
        if inside.ndim > 1:  # a support without an event dimension of its own
            inside = inside.all(-1)
        if bool(inside.all()):
            return self.prior.log_prob(theta) + self.transform.log_abs_det_jacobian(u, theta)
        safe = torch.where(inside[:, None], theta, self.transform(torch.zeros_like(u)))  # any inside point
        value = self.prior.log_prob(safe) + self.transform.log_abs_det_jacobian(u, safe)
        return torch.where(inside, value, -math.inf)

    def check_start(self, u: Tensor, name: str = "log_density") -> Evaluation:
        """Evaluate at the starting points; a NaN or ``+inf`` there is the caller's error.

        Raises:
            ValueError: naming ``log_density`` if it returns the wrong shape, or
                NaN / ``+inf`` at any start, or ``-inf`` at every start.
        """
        with torch.no_grad():
            theta = self.constrain(u)
            raw = self.log_likelihood_fn(theta)
        self.evaluations += 1
        if not isinstance(raw, Tensor) or raw.shape != (u.shape[0],):
            shape = tuple(raw.shape) if isinstance(raw, Tensor) else type(raw).__name__
            raise ValueError(f"{name}: returned {shape} for a batch of {tuple(theta.shape)}, "
                             f"expected shape ({u.shape[0]},)")
        bad = torch.isnan(raw) | (raw == math.inf)
        if bad.any():
            raise ValueError(f"{name}: returned NaN or +inf at {int(bad.sum())} of {u.shape[0]} starting points "
                             f"(first at theta = {theta[bad][0].tolist()}), expected finite values")
        if not torch.isfinite(raw).any():
            raise ValueError(f"{name}: returned -inf at every starting point, expected a finite value somewhere")
        return self.evaluate(u)


def _uniform_box(prior: Distribution) -> tuple[Tensor, Tensor] | None:
    """``(low [d], high - low [d])`` of a uniform box prior over ``[d]``, else ``None``."""
    base = prior.base_dist if isinstance(prior, Independent) and prior.reinterpreted_batch_ndims == 1 else None
    if not isinstance(base, Uniform) or base.low.shape != prior.event_shape:
        return None
    return base.low, base.high - base.low


def halton(index: int, base: int = 2) -> float:
    """Element ``index >= 1`` of the van der Corput (one-dimensional Halton) sequence in ``(0, 1)``.

    Written out because no dependency of ours has it for a scalar stream
    (``scipy.stats.qmc.Halton`` draws scrambled points in batches).
    """
    out, f = 0.0, 1.0 / base
    while index > 0:
        index, digit = divmod(index, base)
        out += f * digit
        f /= base
    return out


__all__ = ["Evaluation", "LogDensity", "UnconstrainedTarget", "halton"]
