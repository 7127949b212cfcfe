"""Metrics shared by every method (METHODS.md section 8), one module per concept:
:mod:`~kdbirl.metrics.policy` (EVD, action loss), :mod:`~kdbirl.metrics.distances`
(Pearson, EPIC, cosine), :mod:`~kdbirl.metrics.calibration` (coverage, SBC, W1, cost).

Pure functions on float64 tensors; the harness calls :func:`summarize` for the
standard set. Conventions:

- Rewards are state rewards ``R [S]`` (or batches ``[K, S]``) received in the
  state the agent acts in, as in :mod:`kdbirl.mdp.planning`.
- The policy that is "optimal for" a reward is the project's optimal agent
  (METHODS.md section 3): greedy in ``Q`` with near-ties (within ``tie_tol``)
  broken uniformly at random, i.e. :func:`kdbirl.mdp.planning.greedy_policy`.
  Returns of such a policy are therefore expectations over the random
  tie-breaking.
- Values are ``V^pi = (I - gamma P_pi)^{-1} R`` to ``1e-10`` by
  :func:`kdbirl.mdp.planning.policy_evaluation` (sweeps on the successor
  structure, no dense solve). Value iteration only picks the policy; the
  optimal return is the value of the optimal greedy policy, evaluated the
  same way, so the two returns an EVD subtracts carry the same kind of error.
"""
from __future__ import annotations

import torch
from torch import Tensor

from kdbirl.mdp.model import TabularMDP
from kdbirl.metrics._common import _state_reward
from kdbirl.metrics.calibration import (
    coverage, posterior_coverage, posterior_wasserstein1, sbc_histogram, sbc_ranks,
    wasserstein1,
)
from kdbirl.metrics.distances import canonicalize, cosine_similarity, epic_distance, pearson
from kdbirl.metrics.policy import (
    PosteriorEVD, action_loss, evd, normalized_evd, posterior_evd, posterior_evd_estimate, truth_returns,
)
from kdbirl.posterior import Posterior

__all__ = [
    "PosteriorEVD", "action_loss", "canonicalize", "cosine_similarity", "coverage", "epic_distance", "evd", "normalized_evd",
    "pearson", "posterior_coverage", "posterior_evd", "posterior_evd_estimate", "posterior_wasserstein1", "sbc_histogram", "sbc_ranks",
    "summarize", "truth_returns", "wasserstein1",
]


def summarize(
    model: TabularMDP,
    true_reward: Tensor,
    posterior: Posterior,
    *,
    true_params: Tensor | None = None,
    level: float = 0.9,
    reference: Posterior | None = None,
    max_samples: int = 1000,
    posterior_evd_rel_se: float | None = None,
    up_to_scale: bool = False,
) -> dict[str, float]:
    """The standard metric set of one posterior, as the harness records it.

    ``R_hat`` is the posterior-mean reward. Keys:

    - ``evd``, ``nevd``, ``action_loss``, ``pearson``, ``epic``: of ``R_hat``
      against the true reward (:func:`evd`, :func:`normalized_evd`,
      :func:`action_loss`, :func:`pearson`, :func:`epic_distance`).
    - ``evd_posterior``: :func:`posterior_evd` of the reward samples (at most
      ``max_samples``); with ``posterior_evd_rel_se`` the adaptive estimate of
      :func:`posterior_evd_estimate`, and then also ``evd_posterior_se`` (its
      Monte Carlo standard error) and ``evd_posterior_samples`` (the samples used).
    - ``coverage_<round(100 level)>`` (``coverage_90`` by default):
      :func:`posterior_coverage` (``None`` for a point estimate).
    - ``coverage_<round(100 level)>_up_to_scale``, only with ``up_to_scale`` (the harness sets it for
      a family whose reward distance is the cosine, which sees rewards only up to a positive scale):
      the same coverage of the unit-norm reward vectors.
    - ``cosine``, only when ``true_params`` is given and the posterior has
      parameters: :func:`cosine_similarity` of the mean parameters and the truth.
    - ``w1_reference``, only when a ``reference`` posterior is given: marginal
      :func:`wasserstein1` between the two weighted reward-sample sets,
      averaged over states.

    Returns:
        A dict of floats (``None`` where a point estimate has no value).
    """
    r_true = _state_reward("true_reward", true_reward, model)
    if posterior.num_states != model.n_states:
        raise ValueError(f"posterior: has {posterior.num_states} states, expected the model's {model.n_states}")
    r_hat = posterior.mean_reward
    post_evd = posterior_evd_estimate(model, r_true, posterior, max_samples=max_samples, rel_se=posterior_evd_rel_se)
    out = {
        "evd": evd(model, r_true, r_hat),
        "evd_posterior": post_evd.value,
        "nevd": normalized_evd(model, r_true, r_hat),
        "action_loss": action_loss(model, r_true, r_hat),
        "pearson": pearson(r_true, r_hat),
        "epic": epic_distance(model, r_true, r_hat),
        f"coverage_{round(level * 100)}": posterior_coverage(posterior, r_true, level),
    }
    if up_to_scale:
        out[f"coverage_{round(level * 100)}_up_to_scale"] = posterior_coverage(posterior, r_true, level,
                                                                               up_to_scale=True)
    if posterior_evd_rel_se is not None:
        out["evd_posterior_se"], out["evd_posterior_samples"] = post_evd.standard_error, post_evd.samples
    if true_params is not None and posterior.mean_params is not None:
        out["cosine"] = cosine_similarity(posterior.mean_params, true_params)
    if reference is not None:
        if reference.num_states != model.n_states:
            raise ValueError(f"reference: has {reference.num_states} states, expected the model's {model.n_states}")
        out["w1_reference"] = posterior_wasserstein1(posterior, reference)
    return {k: None if v is None else float(v) for k, v in out.items()}  # type: ignore[arg-type]
