"""The posterior result every method returns (KD-BIRL, AVRIL, BIRL).

A :class:`Posterior` holds reward samples over states ``[N, S]`` (and the
parameter samples behind them where the method has parameters), optional
sample weights (the exact grid posterior is a weighted set of grid points),
diagnostics and timings. Summaries (mean, standard deviation, central
credible intervals) are computed from the samples unless the method knows
them in closed form (AVRIL's Gaussian), in which case it passes them in.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from kdbirl import io


def _weighted_quantile(x: Tensor, w: Tensor, q: float) -> Tensor:
    """Column-wise quantile of ``x [N, S]`` under weights ``w [N]`` (sum one)."""
    order = torch.argsort(x, dim=0)
    xs = torch.gather(x, 0, order)
    cw = torch.cumsum(w[order], dim=0)
    idx = (cw < q).sum(0).clamp(max=x.shape[0] - 1)
    return xs.gather(0, idx[None]).squeeze(0)


@dataclass
class Posterior:
    """A posterior over rewards, from any method.

    Attributes:
        method: the method's name (``kdbirl-nuts``, ``avril``, ``birl``, ...).
        reward_samples: ``[N, S]`` float64 reward samples over states.
        param_samples: ``[N, d]`` float64 parameter samples, or ``None``.
        weights: ``[N]`` normalised sample weights, or ``None`` for equal weights.
        num_chains: chains the samples are laid out in (chain-major), for diagnostics.
        mean_override, std_override: ``[S]`` closed-form moments, if the method has them.
        diagnostics: scalars or lists (R-hat, ESS, divergences, ELBO, acceptance, ...).
        timings: seconds, e.g. ``{"fit": .., "sample": ..}``.
        extras: tensors a method adds (``policy`` ``[S]``, ``log_density`` ``[N]``, ...).
    """

    method: str
    reward_samples: Tensor
    param_samples: Tensor | None = None
    weights: Tensor | None = None
    num_chains: int = 1
    mean_override: Tensor | None = None
    std_override: Tensor | None = None
    diagnostics: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    extras: dict[str, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        R = torch.as_tensor(self.reward_samples, dtype=torch.float64)
        if R.ndim != 2 or R.shape[0] == 0:
            raise ValueError(f"reward_samples: got shape {tuple(R.shape)}, expected [N >= 1, S]")
        self.reward_samples = R
        N = R.shape[0]
        if self.param_samples is not None:
            p = torch.as_tensor(self.param_samples, dtype=torch.float64)
            if p.ndim != 2 or p.shape[0] != N:
                raise ValueError(f"param_samples: got shape {tuple(p.shape)}, expected [{N}, d]")
            self.param_samples = p
        if self.weights is not None:
            w = torch.as_tensor(self.weights, dtype=torch.float64)
            if w.shape != (N,) or (w < 0).any() or not torch.isclose(w.sum(), torch.ones((), dtype=w.dtype)):
                raise ValueError(f"weights: expected [{N}] non-negative values summing to one")
            self.weights = w
        if N % self.num_chains:
            raise ValueError(f"num_chains: {self.num_chains} does not divide the {N} samples")

    @property
    def n_states(self) -> int:
        return self.reward_samples.shape[1]

    def _w(self) -> Tensor:
        N = self.reward_samples.shape[0]
        return self.weights if self.weights is not None else torch.full((N,), 1.0 / N, dtype=torch.float64)

    @property
    def mean_reward(self) -> Tensor:
        """``[S]`` posterior mean reward."""
        if self.mean_override is not None:
            return self.mean_override
        return self._w() @ self.reward_samples

    @property
    def std_reward(self) -> Tensor:
        """``[S]`` posterior standard deviation of the reward per state."""
        if self.std_override is not None:
            return self.std_override
        dev = self.reward_samples - (self._w() @ self.reward_samples)
        return (self._w() @ dev.pow(2)).sqrt()

    @property
    def mean_params(self) -> Tensor | None:
        """``[d]`` posterior mean parameters, where there are parameters."""
        return None if self.param_samples is None else self._w() @ self.param_samples

    def credible_interval(self, level: float = 0.9) -> tuple[Tensor, Tensor]:
        """Central credible interval per state, ``([S], [S])``."""
        if not 0.0 < level < 1.0:
            raise ValueError(f"level: got {level}, expected a number in (0, 1)")
        lo, hi = (1 - level) / 2, (1 + level) / 2
        if self.mean_override is not None and self.std_override is not None and self.extras.get("gaussian") is not None:
            normal = torch.distributions.Normal(self.mean_override, self.std_override.clamp_min(1e-300))
            return normal.icdf(torch.tensor(lo)), normal.icdf(torch.tensor(hi))
        w = self._w()
        return _weighted_quantile(self.reward_samples, w, lo), _weighted_quantile(self.reward_samples, w, hi)

    def param_interval(self, level: float = 0.9) -> tuple[Tensor, Tensor] | None:
        """Central credible interval per parameter, ``([d], [d])``; ``None`` without parameters."""
        if not 0.0 < level < 1.0:
            raise ValueError(f"level: got {level}, expected a number in (0, 1)")
        if self.param_samples is None:
            return None
        w = self._w()
        return (_weighted_quantile(self.param_samples, w, (1 - level) / 2),
                _weighted_quantile(self.param_samples, w, (1 + level) / 2))

    def chains(self, params: bool = True) -> Tensor:
        """Samples as ``[C, N / C, d]`` (parameters, else rewards)."""
        x = self.param_samples if params and self.param_samples is not None else self.reward_samples
        return x.reshape(self.num_chains, -1, x.shape[-1])

    def save(self, path: str | Path) -> None:
        """Write atomically (safetensors + JSON metadata)."""
        tensors = {"reward_samples": self.reward_samples}
        for name in ("param_samples", "weights", "mean_override", "std_override"):
            if getattr(self, name) is not None:
                tensors[name] = getattr(self, name)
        tensors.update({f"extras.{k}": v for k, v in self.extras.items()})
        meta = {"method": self.method, "num_chains": self.num_chains,
                "diagnostics": self.diagnostics, "timings": self.timings}
        io.save_tensors(path, tensors, kind="posterior", metadata=json.loads(json.dumps(meta, default=float)))

    @classmethod
    def load(cls, path: str | Path) -> Posterior:
        tensors, meta = io.load_tensors(path, kind="posterior")
        extras = {k[len("extras."):]: v for k, v in tensors.items() if k.startswith("extras.")}
        return cls(
            method=meta["method"], reward_samples=tensors["reward_samples"],
            param_samples=tensors.get("param_samples"), weights=tensors.get("weights"),
            num_chains=meta["num_chains"], mean_override=tensors.get("mean_override"),
            std_override=tensors.get("std_override"), diagnostics=meta["diagnostics"],
            timings=meta["timings"], extras=extras,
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
