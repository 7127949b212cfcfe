"""The posterior result every method returns (KD-BIRL, AVRIL, BIRL).

A :class:`Posterior` holds posterior samples, optional sample weights (the
exact grid posterior is a weighted set of grid points), diagnostics and
timings. The samples are either

- reward samples over states ``[N, S]`` (methods without parameters, or with
  parameters the rewards are not linear in), or
- parameter samples ``[N, d]`` and a ``reward_basis [S, d]`` with
  ``R = theta @ reward_basis.T`` (families linear in their parameters). The
  ``[N, S]`` reward matrix is then never stored: the mean and standard
  deviation come from the parameters' moments, and credible intervals are
  computed a block of states at a time (:meth:`Posterior.reward_columns`),
  so a 10201-point grid posterior at l = 128 costs 160 kB, not 1.3 GB.

Summaries are computed from the samples unless the method knows them in
closed form (AVRIL's Gaussian), in which case it passes them in.
"""
from __future__ import annotations

import warnings

import json
import math
from pathlib import Path
from typing import Any, Iterator

import torch
from torch import Tensor

from kdbirl import io
from kdbirl.validate import check_int

FORMAT_VERSION = 2
"""Posterior files: 2 adds ``reward_basis`` (lazy rewards); version 1 files still load."""
_READABLE_VERSIONS = (2, 1)
_BLOCK_ELEMENTS = 1 << 22
"""Reward values materialised at once by the lazy summaries (32 MiB of float64)."""


def _weighted_quantiles(x: Tensor, w: Tensor | None, qs: tuple[float, ...]) -> list[Tensor]:
    """Column-wise quantiles of ``x [N, S]`` under weights ``w [N]`` (sum one), one ``[S]``
    per level in ``qs``: the smallest sample whose cumulative weight reaches ``q``.

    ``w = None`` means equal weights: the ``ceil(q N)``-th smallest sample (up
    to a ``1e-9`` slack for rounding in ``q N``), found by selection, not a
    sort: the largest of the ``k`` smallest (or the smallest of the ``N - k + 1``
    largest), which ``topk`` finds about twice as fast as ``kthvalue`` for the
    tails a credible interval asks for (measured, ``docs/scale.md``). Weighted
    samples are sorted once for all levels.
    """
    N = x.shape[0]
    rows = x.T.contiguous()  # [S, N]: selecting in and sorting contiguous rows is the fast layout
    if w is None:
        out = []
        for q in qs:
            k = min(N, max(1, math.ceil(q * N - 1e-9)))
            if k <= N - k + 1:
                out.append(torch.topk(rows, k, dim=-1, largest=False, sorted=False).values.amax(-1))
            else:
                out.append(torch.topk(rows, N - k + 1, dim=-1, largest=True, sorted=False).values.amin(-1))
        return out
    xs, order = torch.sort(rows, dim=-1)
    cw = torch.cumsum(w[order], dim=-1)
    return [xs.gather(-1, (cw < q).sum(-1).clamp(max=N - 1)[:, None]).squeeze(-1) for q in qs]


def _finite(name: str, value: Any) -> Tensor | None:
    """``value`` as a float64 tensor (``None`` stays ``None``); NaN or inf is one ``ValueError`` naming
    ``name`` and the first bad position (a NaN sample would make every summary NaN without a word)."""
    if value is None:
        return None
    try:
        t = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{name}: got a {type(value).__name__}, expected real numbers ({exc})") from None
    bad = ~torch.isfinite(t)
    if bad.any():
        where = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(f"{name}: got {float(t[where])} at index {list(where)}, expected finite values")
    return t


class Posterior:
    """A posterior over rewards, from any method.

    Args:
        method: the method's name (``kdbirl-nuts``, ``avril``, ``birl``, ...).
        reward_samples: ``[N, S]`` float64 reward samples over states, or
            ``None`` when ``reward_basis`` gives them.
        param_samples: ``[N, d]`` float64 parameter samples, or ``None``.
        weights: ``[N]`` normalised sample weights, or ``None`` for equal weights.
        num_chains: chains the samples are laid out in (chain-major), for diagnostics.
        mean_override, std_override: ``[S]`` closed-form moments, if the method has them.
        diagnostics: scalars or lists (R-hat, ESS, divergences, ELBO, acceptance, ...).
        timings: seconds, e.g. ``{"fit": .., "sample": ..}``.
        extras: tensors a method adds (``policy`` ``[S]``, ``log_density`` ``[N]``, ...).
        reward_basis: ``[S, d]`` with ``R = param_samples @ reward_basis.T``; then
            ``reward_samples`` must be ``None`` and is computed on demand.
        point_estimate: the method gives an estimate, not a posterior (MaxEnt IRL): one
            sample, and no calibration to report (coverage and SBC are left blank).
    """

    def __init__(self, method: str, reward_samples: Tensor | None = None, param_samples: Tensor | None = None,
                 weights: Tensor | None = None, num_chains: int = 1, mean_override: Tensor | None = None,
                 std_override: Tensor | None = None, diagnostics: dict[str, Any] | None = None,
                 timings: dict[str, float] | None = None, extras: dict[str, Tensor] | None = None,
                 reward_basis: Tensor | None = None, point_estimate: bool = False) -> None:
        if not isinstance(method, str) or not method:
            raise ValueError(f"method: got {method!r}, expected the method's name (a non-empty string)")
        self.method = method
        self.point_estimate = bool(point_estimate)
        self.num_chains = check_int("num_chains", num_chains, minimum=1)
        self.mean_override, self.std_override = (_finite("mean_override", mean_override),
                                                 _finite("std_override", std_override))
        self.diagnostics = dict(diagnostics or {})
        self.timings = dict(timings or {})
        self.extras = dict(extras or {})
        self.param_samples = _finite("param_samples", param_samples)
        if reward_basis is not None:
            if reward_samples is not None:
                raise ValueError("reward_samples: got samples and a reward_basis, expected one or the other")
            basis = _finite("reward_basis", reward_basis)
            p = self.param_samples
            if p is None or p.ndim != 2 or p.shape[0] == 0 or basis.ndim != 2 or basis.shape[1] != p.shape[1] \
                    or basis.shape[0] == 0:
                raise ValueError(f"reward_basis: got shape {tuple(basis.shape)}, expected [S >= 1, d] with param_samples "
                                 f"[N >= 1, d] (got {None if p is None else tuple(p.shape)})")
            self.reward_basis: Tensor | None = basis
            self._rewards: Tensor | None = None
        else:
            if reward_samples is None:
                raise ValueError("reward_samples: got None, expected [N, S] samples (or param_samples and a reward_basis)")
            R = _finite("reward_samples", reward_samples)
            if R.ndim != 2 or R.shape[0] == 0 or R.shape[1] == 0:
                raise ValueError(f"reward_samples: got shape {tuple(R.shape)}, expected [N >= 1, S >= 1]")
            self.reward_basis, self._rewards = None, R
            if self.param_samples is not None and (self.param_samples.ndim != 2 or
                                                   self.param_samples.shape[0] != R.shape[0]):
                raise ValueError(f"param_samples: got shape {tuple(self.param_samples.shape)}, "
                                 f"expected [{R.shape[0]}, d]")
        N = self.num_samples
        if weights is not None:
            w = _finite("weights", weights)
            if w.shape != (N,) or (w < 0).any() or not torch.isclose(w.sum(), torch.ones((), dtype=w.dtype)):
                raise ValueError(f"weights: got shape {tuple(w.shape)} summing to {float(w.sum()):.6g}, "
                                 f"expected [{N}] non-negative values summing to one")
            weights = w
        self.weights: Tensor | None = weights
        if N % self.num_chains:
            raise ValueError(f"num_chains: got {self.num_chains}, expected a divisor of the {N} samples "
                             "(chains of equal length)")
        if self.point_estimate and N != 1:
            raise ValueError(f"point_estimate: got {N} samples, expected one (a point estimate)")

    # ------------------------------------------------------------------ samples

    @property
    def is_lazy(self) -> bool:
        """True when rewards are computed from parameters (``reward_basis``) on demand."""
        return self.reward_basis is not None

    @property
    def num_samples(self) -> int:
        """``N``, the number of samples (all chains together)."""
        return self.param_samples.shape[0] if self.is_lazy else self._rewards.shape[0]  # type: ignore[union-attr]

    @property
    def num_states(self) -> int:
        """``S``, the number of states of the rewards."""
        return self.reward_basis.shape[0] if self.is_lazy else self._rewards.shape[1]  # type: ignore[union-attr]

    @property
    def n_samples(self) -> int:
        """Deprecated for one release: :attr:`num_samples` (the settings' vocabulary)."""
        warnings.warn("Posterior.n_samples is deprecated; use num_samples", DeprecationWarning, stacklevel=2)
        return self.num_samples

    @property
    def n_states(self) -> int:
        """Deprecated for one release: :attr:`num_states`."""
        warnings.warn("Posterior.n_states is deprecated; use num_states", DeprecationWarning, stacklevel=2)
        return self.num_states

    @property
    def reward_samples(self) -> Tensor:
        """``[N, S]`` reward samples (materialised on each access for a lazy posterior)."""
        if self._rewards is not None:
            return self._rewards
        return self.param_samples @ self.reward_basis.T  # type: ignore[operator, union-attr]

    def rewards_at(self, index: Tensor) -> Tensor:
        """``[M, S]`` rewards of the samples ``index [M]``, without forming the rest."""
        if self._rewards is not None:
            return self._rewards[index]
        return self.param_samples[index] @ self.reward_basis.T  # type: ignore[index, union-attr]

    def reward_columns(self, states: slice, index: Tensor | None = None) -> Tensor:
        """``[N, s]`` rewards of a block of states (of the samples ``index`` if given)."""
        if self._rewards is not None:
            R = self._rewards[:, states]
            return R if index is None else R[index]
        p = self.param_samples if index is None else self.param_samples[index]  # type: ignore[index]
        return p @ self.reward_basis[states].T  # type: ignore[index]

    def state_blocks(self, n_rows: int) -> Iterator[slice]:
        """Slices of states whose ``[n_rows, block]`` reward block fits ``_BLOCK_ELEMENTS``."""
        step = max(1, _BLOCK_ELEMENTS // max(1, n_rows))
        for start in range(0, self.num_states, step):
            yield slice(start, min(start + step, self.num_states))

    @property
    def sample_weights(self) -> Tensor:
        """``[N]`` the samples' weights (``1 / N`` each without ``weights``)."""
        N = self.num_samples
        return self.weights if self.weights is not None else torch.full((N,), 1.0 / N, dtype=torch.float64)

    # ------------------------------------------------------------------ summaries

    @property
    def mean_reward(self) -> Tensor:
        """``[S]`` posterior mean reward."""
        if self.mean_override is not None:
            return self.mean_override
        if self.is_lazy:
            return self.reward_basis @ (self.sample_weights @ self.param_samples)  # type: ignore[operator]
        return self.sample_weights @ self._rewards

    @property
    def std_reward(self) -> Tensor:
        """``[S]`` posterior standard deviation of the reward per state."""
        if self.std_override is not None:
            return self.std_override
        w = self.sample_weights
        if self.is_lazy:  # Var[phi_s . theta] = phi_s^T Cov[theta] phi_s
            dev = self.param_samples - w @ self.param_samples  # type: ignore[operator]
            cov = (dev * w[:, None]).T @ dev
            return ((self.reward_basis @ cov) * self.reward_basis).sum(-1).clamp_min(0.0).sqrt()  # type: ignore
        dev = self._rewards - (w @ self._rewards)
        return (w @ dev.pow(2)).sqrt()

    @property
    def mean_params(self) -> Tensor | None:
        """``[d]`` posterior mean parameters, where there are parameters."""
        return None if self.param_samples is None else self.sample_weights @ self.param_samples

    def credible_interval(self, level: float = 0.9, *, up_to_scale: bool = False) -> tuple[Tensor, Tensor]:
        """Central credible interval per state, ``([S], [S])``.

        Samples with zero weight (most of a grid posterior's points) are
        dropped first, which leaves every quantile unchanged; the rest are
        sorted a block of states at a time, so no ``[N, S]`` matrix is formed.

        ``up_to_scale``: the intervals of the unit-norm reward vector ``R / |R|_2`` (each sample
        divided by its own norm over the states; samples with norm 0, which have no direction, are
        dropped and the others' weights renormalised), for rewards seen only up to a positive scale
        (a likelihood under the cosine reward distance). Always from the samples, also where a
        Gaussian summary (AVRIL's) gives the plain intervals.
        """
        if not 0.0 < level < 1.0:
            raise ValueError(f"level: got {level}, expected a number in (0, 1)")
        if not isinstance(up_to_scale, bool):
            raise ValueError(f"up_to_scale: got {up_to_scale!r}, expected True or False")
        lo, hi = (1 - level) / 2, (1 + level) / 2
        if not up_to_scale and self.mean_override is not None and self.std_override is not None \
                and self.extras.get("gaussian") is not None:
            normal = torch.distributions.Normal(self.mean_override, self.std_override.clamp_min(1e-300))
            return normal.icdf(torch.tensor(lo)), normal.icdf(torch.tensor(hi))
        if self.weights is None:
            keep, w = torch.arange(self.num_samples), None
        else:
            keep = torch.nonzero(self.weights > 0).squeeze(-1)
            w = self.weights[keep]
        norms = None
        if up_to_scale:
            norms = self.reward_norms(keep)
            if not bool((norms > 0).all()):
                nonzero = norms > 0
                if not bool(nonzero.any()):
                    raise ValueError("up_to_scale: every sample's reward is zero, expected one with a direction")
                keep, norms = keep[nonzero], norms[nonzero]
                w = (torch.full((keep.shape[0],), 1.0 / keep.shape[0], dtype=torch.float64) if w is None
                     else w[nonzero] / w[nonzero].sum())
        lower, upper = [], []
        for states in self.state_blocks(keep.shape[0]):
            R = self.reward_columns(states, keep)
            if norms is not None:
                R = R / norms[:, None]
            low, high = _weighted_quantiles(R, w, (lo, hi))
            lower.append(low)
            upper.append(high)
        return torch.cat(lower), torch.cat(upper)

    def reward_norms(self, index: Tensor | None = None) -> Tensor:
        """``[N]`` (or ``[M]`` for the samples ``index``) Euclidean norms of the reward samples over
        the states, one pass over blocks of states; the squares are summed over each sample's largest
        absolute value so far (rescaled when it grows, as LAPACK's ``nrm2`` does), so that neither tiny
        nor huge rewards leave the float range."""
        n = self.num_samples if index is None else index.shape[0]
        top = torch.zeros(n, dtype=torch.float64)
        sq = torch.zeros(n, dtype=torch.float64)
        for states in self.state_blocks(n):
            R = self.reward_columns(states, index)
            grown = torch.maximum(top, R.abs().amax(1))
            unit = torch.where(grown > 0, grown, torch.ones_like(grown))
            sq = sq * (top / unit).square() + (R / unit[:, None]).square().sum(1)
            top = grown
        return top * sq.sqrt()

    def param_interval(self, level: float = 0.9) -> tuple[Tensor, Tensor] | None:
        """Central credible interval per parameter, ``([d], [d])``; ``None`` without parameters."""
        if not 0.0 < level < 1.0:
            raise ValueError(f"level: got {level}, expected a number in (0, 1)")
        if self.param_samples is None:
            return None
        w = self.weights
        low, high = _weighted_quantiles(self.param_samples, w, ((1 - level) / 2, (1 + level) / 2))
        return low, high

    def chains(self, params: bool = True) -> Tensor:
        """Samples as ``[C, N / C, d]`` (parameters, else rewards)."""
        x = self.param_samples if params and self.param_samples is not None else self.reward_samples
        return x.reshape(self.num_chains, -1, x.shape[-1])

    # ------------------------------------------------------------------ files

    def save(self, path: str | Path) -> None:
        """Write atomically (safetensors + JSON metadata; format version 2)."""
        tensors = {} if self.is_lazy else {"reward_samples": self._rewards}
        for name in ("param_samples", "weights", "mean_override", "std_override", "reward_basis"):
            if getattr(self, name) is not None:
                tensors[name] = getattr(self, name)
        tensors.update({f"extras.{k}": v for k, v in self.extras.items()})
        meta = {"method": self.method, "num_chains": self.num_chains, "point_estimate": self.point_estimate,
                "diagnostics": self.diagnostics, "timings": self.timings}
        io.save_tensors(path, tensors, kind="posterior", metadata=json.loads(json.dumps(meta, default=float)),
                        version=FORMAT_VERSION)

    @classmethod
    def load(cls, path: str | Path) -> Posterior:
        """Read a file written by :meth:`save` (format 2, or format 1 of earlier releases)."""
        for version in _READABLE_VERSIONS:
            try:
                tensors, meta = io.load_tensors(path, kind="posterior", version=version)
                break
            except ValueError as exc:
                if "format version" not in str(exc) or version == _READABLE_VERSIONS[-1]:
                    raise
        extras = {k[len("extras."):]: v for k, v in tensors.items() if k.startswith("extras.")}
        return cls(
            method=meta["method"], reward_samples=tensors.get("reward_samples"),
            param_samples=tensors.get("param_samples"), weights=tensors.get("weights"),
            num_chains=meta["num_chains"], mean_override=tensors.get("mean_override"),
            std_override=tensors.get("std_override"), diagnostics=meta["diagnostics"],
            timings=meta["timings"], extras=extras, reward_basis=tensors.get("reward_basis"),
            point_estimate=bool(meta.get("point_estimate", False)),
        )

    def to_inference_data(self):
        """ArviZ ``InferenceData`` of the (unweighted) samples; needs ``arviz``."""
        try:
            import arviz as az
        except ImportError as exc:  # optional extra
            raise ImportError("to_inference_data needs arviz: pip install 'kdbirl[arviz]'") from exc
        if self.weights is not None:
            raise ValueError("weights: a weighted (grid) posterior has no chains to convert")
        post = {"reward": self.chains(params=False).numpy()}
        if self.param_samples is not None:
            post["theta"] = self.chains(params=True).numpy()
        return az.from_dict(posterior=post)

    def __repr__(self) -> str:
        kind = ("lazy" if self.is_lazy else "materialised") + (", point estimate" if self.point_estimate else "")
        return f"Posterior(method={self.method!r}, samples={self.num_samples}, states={self.num_states}, {kind})"
