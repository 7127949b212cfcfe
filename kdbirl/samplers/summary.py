"""Convergence summaries of a population of chains (TEMPORARY: pyro's split R-hat and ESS until
kdbirl.diagnostics lands)."""
from __future__ import annotations

from typing import Any

from pyro.ops.stats import effective_sample_size, split_gelman_rubin
from torch import Tensor


def chain_summary(samples: Tensor, *, num_superchains: int = 1) -> dict[str, Any]:
    ess = effective_sample_size(samples, chain_dim=0, sample_dim=1)
    rhat = split_gelman_rubin(samples, chain_dim=0, sample_dim=1)
    return {"ess": ess.tolist(), "ess_min": float(ess.min()), "r_hat": rhat.tolist(), "r_hat_max": float(rhat.max())}
