"""Simulation-based calibration of every method (METHODS.md section 10).

For simulation ``i`` of a method: draw the truth ``theta*`` from the config's
prior box, generate the expert's data exactly as ``kdbirl run`` does
(:func:`kdbirl.harness.make_problem`: same agent kind, horizon, random starts
and number of pairs), fit the method, take ``L`` nearly independent posterior
draws (:func:`posterior_draws`) and record the rank of every test quantity of
the truth among them (:func:`sbc_quantities`). A calibrated posterior gives
ranks uniform on ``{0, ..., L}``; :mod:`kdbirl.studies.rank_tests` tests that.

The unit of work is :func:`simulate` ``(config, method key, simulation index)
-> record``, a pure function of its arguments (seeds are derived from the
config's first seed and the index), so an executor can run simulations as
independent tasks. :func:`run_sbc` runs the plan on an executor
(``kdbirl/executors``; serial by default), writes each record atomically to
``DIR/sims/<method key>/sim-<index>.json`` as soon as it is done (a rerun reuses the records whose config hash matches, like
``kdbirl run``), then writes ``DIR/sbc.json`` (format in ``docs/calibration.md``)
(the CLI then asks the report for the figures, :mod:`kdbirl.report.sbc_figures`).
An amortised method (NPE, NLE) is trained once per SBC on every executor: its first
simulation runs here and the others get the trained network with their task
(:func:`train_amortised`).

Size: one study's plan, simulation, record, resumption and summary (ranks, coverage, loss-bound
validity, amortised timings) share their seeds and hashes, and read best in one place.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch
from torch import Tensor

from kdbirl import io
from kdbirl.validate import check_int
from kdbirl.config import ExperimentConfig, as_config
from kdbirl.decisions import evd_distribution, order_statistic_index
from kdbirl.diagnostics import ess_bulk
from kdbirl.executors import Executor, SerialExecutor, Task, TaskOutcome, raise_failures
from kdbirl.harness import check_methods, config_hash, environment, make_problem, package_versions, resolved_settings
from kdbirl.mdp.planning import greedy_policy, value_iteration
from kdbirl.methods import get_method
from kdbirl.metrics import sbc_ranks
from kdbirl.posterior import Posterior
from kdbirl.reuse import SHARED, MemoSnapshot, reusing
from kdbirl.rewards import RewardFamily
from kdbirl.studies.rank_tests import (
    COVERAGE_LEVELS,
    chi_square_test,
    coverage_from_ranks,
    ecdf_test,
    mean_resultant_length,
)

SBC_FORMAT_VERSION = 1
BOUND_DELTAS = (0.05, 0.1, 0.2)
"""``delta`` of the loss bounds checked per simulation: does the true EVD of the posterior-mean policy lie
under the ``(1 - delta)`` bound (:func:`kdbirl.decisions.loss_bound`)?"""
DEFAULT_DRAWS = 99
"""``L``: 99 draws give 100 rank values, divisible into 10 or 20 equal bins."""
_PRIOR_MC = 20000  # prior draws for the prior variance of derived quantities (rewards)


# --------------------------------------------------------------------------- validation


def is_point_estimate(method_key: str) -> bool:
    """Whether the method of ``method_key`` (``name`` or ``name@variant``) returns a point estimate."""
    return bool(getattr(get_method(method_key.split("@", 1)[0]), "point_estimate", False))


def is_amortised(method_key: str) -> bool:
    """Whether the method of ``method_key`` trains something that does not depend on the expert's
    data (its class says so with ``amortised = True``, as NPE and NLE do), memoised by
    :mod:`kdbirl.reuse`: :func:`run_sbc` then trains it once, here, for every simulation."""
    return bool(getattr(get_method(method_key.split("@", 1)[0]), "amortised", False))


def check_sbc_config(cfg: ExperimentConfig, sims: int, methods: Iterable[str] | None = None) -> list[str]:
    """Raise one ``ValueError`` naming the field unless ``cfg`` can be simulated.

    SBC draws the truth from the config's prior box, so the box must be
    bounded, the config must not sweep, and every method's own prior must be
    that box (a Gaussian method prior would be calibrated against a different
    prior than the one the truths come from).

    Returns:
        The method keys to simulate.
    """
    check_int("sims", sims, minimum=1)
    prior = cfg.reward.prior
    for side in ("low", "high"):
        value = getattr(prior, side) if prior is not None else None
        values = [] if value is None else (value if isinstance(value, list) else [value])
        if any(not math.isfinite(v) for v in values):
            raise ValueError(f"reward.prior.{side}: got {value}, expected finite bounds (SBC draws truths from the "
                             "prior, which must be a bounded box)")
    if cfg.sweep is not None:
        raise ValueError(f"sweep: got key {cfg.sweep.key!r}, expected no sweep in an SBC config (one problem per file)")
    settings = cfg.method_settings()
    # a point estimate (MaxEnt IRL) has no posterior draws to rank: its SBC is left blank
    keys = [k for k in settings if not is_point_estimate(k)] if methods is None else list(methods)
    for i, key in enumerate(keys):
        if key in keys[:i]:
            raise ValueError(f"methods: got {key!r} twice, expected distinct method keys")
        if key not in settings:
            raise ValueError(f"methods: got {key!r}, expected one of the config's {sorted(settings)}")
        if is_point_estimate(key):
            raise ValueError(f"methods: got {key!r}, a point estimate, expected a method with a posterior "
                             "(SBC ranks posterior draws)")
        method_prior = getattr(settings[key], "prior", "uniform")
        if method_prior == "gaussian":  # (AVRIL's standard normal is on state rewards, its model, not a prior choice)
            raise ValueError(f"methods.{key}.prior: got {method_prior!r}, expected 'uniform' (the prior box the "
                             "SBC truths are drawn from)")
    if not keys:
        raise ValueError("methods: got none, expected at least one method to simulate")
    model, family = environment(cfg)  # each method on a problem like the simulations' (a truth from the prior)
    truth = family.rewards(family.sample_prior(1, generator=torch.Generator().manual_seed(0))[0])
    check_methods(cfg, make_problem(cfg, model, family, truth, cfg.seeds[0])[0], keys)
    return keys


# --------------------------------------------------------------------------- draws and quantities


@dataclass(frozen=True)
class PosteriorDraws:
    """``L`` nearly independent draws of one posterior, for ranks."""

    rewards: Tensor
    """``[L, S]`` reward draws."""
    params: Tensor | None
    """``[L, d]`` parameter draws (methods with parameters), same rows as ``rewards``."""
    source: str
    """How they were taken: ``resampled`` (weighted), ``thinned`` (MCMC, by ESS) or ``iid``."""
    effective_draws: float
    """Draws the set is worth: the ESS for MCMC, ``L`` otherwise."""


def posterior_draws(posterior: Posterior, num_draws: int, generator: torch.Generator) -> PosteriorDraws:
    """``num_draws`` draws of ``posterior`` that are (nearly) independent.

    - Weighted posteriors (a grid, importance weights) are resampled with
      replacement in proportion to their weights.
    - Unweighted draws are thinned to about their effective sample size
      (the smallest bulk ESS over parameters, or over state rewards for
      methods without parameters, by :func:`kdbirl.diagnostics.ess_bulk` on
      the posterior's chains): every ``floor(N / ESS)``-th draw, then ``L``
      of those at even spacing. Independent draws (AVRIL's Gaussian) have an
      ESS near ``N`` and are kept as they are. When fewer than ``L``
      effective draws exist the thinned draws are resampled
      (``effective_draws`` says so).
    """
    L = check_int("num_draws", num_draws, minimum=1)
    N = posterior.reward_samples.shape[0]
    if posterior.weights is not None:
        idx = torch.multinomial(posterior.weights, L, replacement=True, generator=generator)
        source, effective = "resampled", float(L)
    else:
        chains = posterior.chains(params=True)
        ess = float(ess_bulk(chains).min()) if chains.shape[1] >= 4 else float(N)
        ess = ess if math.isfinite(ess) and ess > 0 else 1.0
        stride = max(1, int(N // ess))
        thinned = torch.arange(0, N, stride)
        if thinned.numel() >= L:
            idx = thinned[torch.linspace(0, thinned.numel() - 1, L).round().long()]
        else:
            idx = thinned[torch.randint(0, thinned.numel(), (L,), generator=generator)]
        source = "thinned" if stride > 1 else "iid"
        effective = min(ess, float(L))
    params = None if posterior.param_samples is None else posterior.param_samples[idx]
    return PosteriorDraws(posterior.reward_samples[idx], params, source, effective)


def sbc_quantities(family: RewardFamily, rewards: Tensor, params: Tensor | None) -> dict[str, Tensor]:
    """The SBC test quantities of rewards ``[B, S]`` and parameters ``[B, d]``.

    - ``theta[j]``: every parameter (when the method has parameters);
    - ``direction``: ``atan2(theta_2, theta_1)`` for two-parameter linear /
      feature rewards (what the cosine reward distance identifies);
    - ``reward[s]``: the reward at every state;
    - ``argmax``: the state of largest reward, for the nonparametric (goal) family.

    Returns:
        ``{name: [B]}`` float64 tensors.
    """
    out: dict[str, Tensor] = {}
    if params is not None:
        for j in range(params.shape[1]):
            out[f"theta[{j}]"] = params[:, j]
        if family.name in ("linear", "features") and params.shape[1] == 2:
            out["direction"] = torch.atan2(params[:, 1], params[:, 0])
    for s in range(rewards.shape[1]):
        out[f"reward[{s}]"] = rewards[:, s]
    if family.name == "nonparametric":
        out["argmax"] = rewards.argmax(1).to(torch.float64)
    return out


DISCRETE_QUANTITIES = ("argmax",)
"""Quantities with atoms: their ties are broken at random and they get no variance-based contraction."""


def ranks_with_ties(truth: Tensor, draws: Tensor, generator: torch.Generator) -> Tensor:
    """Ranks ``[Q]`` of ``truth [Q]`` among ``draws [L, Q]``, ties broken uniformly at random.

    A truth tied with ``t`` draws gets a rank uniform on ``{b, ..., b + t}``
    with ``b`` the draws strictly below (METHODS.md section 10), so discrete
    quantities keep uniform ranks under calibration.
    """
    below = sbc_ranks(truth, draws)
    ties = (draws == truth).sum(0)
    extra = torch.floor(torch.rand(truth.shape, dtype=torch.float64, generator=generator) * (ties + 1)).long()
    return below + extra


# --------------------------------------------------------------------------- one simulation


def simulation_seeds(cfg: ExperimentConfig, sim_index: int) -> tuple[int, int, int, int]:
    """``(truth, data, method, draws)`` seeds of simulation ``sim_index``: independent
    streams from one ``numpy.random.SeedSequence`` of the config's first seed and the index."""
    seq = np.random.SeedSequence([cfg.seeds[0], check_int("sim_index", sim_index, minimum=0)])
    return tuple(int(v) % (2**31 - 1) for v in seq.generate_state(4))  # type: ignore[return-value]


def simulate(cfg: ExperimentConfig, method_key: str, sim_index: int, *, num_draws: int = DEFAULT_DRAWS,
             show_progress: bool = False, trained: MemoSnapshot | None = None) -> dict[str, Any]:
    """One SBC simulation of one method: truth from the prior, data, fit, ranks.

    Args:
        cfg: an experiment config (its ``reward.true`` is ignored).
        method_key: a key of ``cfg.methods`` (``name`` or ``name@label``).
        sim_index: the simulation's index; with the config it fixes every seed.
        num_draws: ``L``, posterior draws per rank.
        trained: what an amortised method's fit built in another process (:func:`run_sbc`),
            taken into this process's memo first, so that the fit reuses it instead of training.

    Returns:
        A JSON-ready record: ``sim``, ``method``, ``true_params``, ``ranks``
        ``{quantity: rank}``, ``posterior_var`` ``{quantity: variance of the
        draws}`` (continuous quantities), ``resultant_length`` (direction),
        ``draws`` (source, effective draws), ``seconds`` and ``bound`` (the loss-bound checks of
        :func:`bound_checks` at :data:`BOUND_DELTAS`).
    """
    L = check_int("num_draws", num_draws, minimum=1)
    if trained is not None:
        SHARED.preload(trained)  # before the clock starts: the training's cost is in the record that trained
    truth_seed, data_seed, method_seed, draws_seed = simulation_seeds(cfg, sim_index)
    model, family = environment(cfg)
    theta = family.sample_prior(1, generator=torch.Generator().manual_seed(truth_seed))[0]
    reward = family.rewards(theta)
    t0 = time.perf_counter()
    problem, _ = make_problem(cfg, model, family, reward, data_seed)
    method = get_method(method_key.split("@", 1)[0])(cfg.method_settings()[method_key])
    with reusing():  # an amortised method (NPE, NLE) trains once per process, not once per simulation
        posterior = method.fit(problem, seed=method_seed, show_progress=show_progress)
    seconds = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(draws_seed)
    draws = posterior_draws(posterior, L, gen)
    has_params = draws.params is not None
    q_true = sbc_quantities(family, reward[None], theta[None] if has_params else None)
    q_draws = sbc_quantities(family, draws.rewards, draws.params)
    names = list(q_draws)
    truth_vec = torch.stack([q_true[k][0] for k in names])
    ranks = ranks_with_ties(truth_vec, torch.stack([q_draws[k] for k in names], 1), gen)
    record: dict[str, Any] = {
        "format_version": SBC_FORMAT_VERSION,
        "sim": sim_index,
        "method_key": method_key,
        "method": posterior.method,
        "true_params": theta.tolist(),
        "ranks": {k: int(r) for k, r in zip(names, ranks)},
        "posterior_var": {k: float(v.var()) for k, v in q_draws.items()
                          if k not in DISCRETE_QUANTITIES and k != "direction"},
        "draws": {"source": draws.source, "effective": draws.effective_draws, "L": L},
        "seconds": seconds,
        "timings": {k: float(v) for k, v in posterior.timings.items()},
    }
    if "direction" in q_draws:
        record["resultant_length"] = float(mean_resultant_length(q_draws["direction"]))
    record["bound"] = bound_checks(model, reward, posterior.mean_reward, draws.rewards)
    return record


def bound_checks(model, reward: Tensor, mean_reward: Tensor, draws: Tensor,
                 deltas: Iterable[float] = BOUND_DELTAS) -> dict[str, Any]:
    """Whether the true EVD of the posterior-mean policy lies under its ``(1 - delta)`` loss bound.

    The policy is greedy on ``mean_reward [S]`` (ties uniform: the policy the EVD metric scores);
    its bound (:func:`kdbirl.decisions.loss_bound`, the order-statistic bound) is taken over the
    simulation's ``L`` nearly independent posterior draws ``[L, S]`` (:func:`posterior_draws`), so
    every method's bound rests on the same number of independent samples. ``L < 59`` gives an
    infinite bound at ``delta = 0.05`` (recorded as ``None``; it holds vacuously).

    Returns:
        ``deltas``, ``values`` (the bounds, ``None`` if infinite), ``true_evd`` and ``holds`` (per delta).
    """
    policy = greedy_policy(value_iteration(model, mean_reward).q_values)
    true_evd = max(0.0, float(evd_distribution(model, policy, reward[None])[0]))
    # the draws are equally weighted, so each delta's bound is one order statistic of the same EVD
    # draws: evaluated once here, where loss_bound(model, policy, draws, delta=d).value would solve
    # them again per delta (16 of the 54 s a profiled 100-simulation NPE SBC spent in run_sbc)
    ordered = torch.sort(evd_distribution(model, policy, draws)).values
    values, holds = [], []
    for delta in deltas:
        k = order_statistic_index(ordered.shape[0], 1.0 - delta, 1.0 - delta)
        value = math.inf if k is None else float(ordered[k - 1])
        values.append(value if math.isfinite(value) else None)
        holds.append(bool(true_evd <= value))
    return {"deltas": list(deltas), "values": values, "true_evd": true_evd, "holds": holds}


# --------------------------------------------------------------------------- many simulations


def record_path(out_dir: str | Path, method_key: str, sim_index: int) -> Path:
    """Where :func:`run_sbc` keeps the record of one simulation."""
    return Path(out_dir) / "sims" / method_key / f"sim-{sim_index:05d}.json"


def plan_sbc(cfg: ExperimentConfig, sims: int, methods: Iterable[str] | None = None,
             max_sims: dict[str, int] | None = None) -> list[tuple[str, int]]:
    """``(method key, simulation index)`` of every simulation to run.

    ``max_sims`` caps the count per method key (e.g. fewer for a slow method).
    """
    keys = check_sbc_config(cfg, sims, methods)
    caps = dict(max_sims or {})
    for key, cap in caps.items():
        if key not in keys:
            raise ValueError(f"max_sims: got key {key!r}, expected one of the simulated methods {keys}")
        check_int(f"max_sims.{key}", cap, minimum=1)
    return [(key, i) for key in keys for i in range(min(sims, caps.get(key, sims)))]


def record_digest(cfg: ExperimentConfig, method_key: str) -> str:
    """What a simulation record of ``method_key`` depends on: the config with only
    that method (and ``show_progress`` at a fixed value), hashed as
    :func:`kdbirl.harness.config_hash` hashes a config, and the method's settings with this
    release's defaults (:func:`kdbirl.harness.resolved_settings`: a record simulated before a
    default changed is simulated again). Adding, removing or retuning another method keeps this
    method's records valid on a rerun."""
    only = cfg.model_copy(update={"methods": {method_key: cfg.methods[method_key]}, "show_progress": True})
    content = {"config": config_hash(only), "settings": resolved_settings(only)}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


def _load_record(path: Path, digest: str, num_draws: int) -> dict[str, Any] | None:
    saved = io.read_json_object(path)  # None for a torn or foreign file: simulated again
    record = None if saved is None else saved.get("record")
    if not isinstance(record, dict) or saved.get("config_hash") != digest:
        return None
    draws = record.get("draws")
    if not isinstance(record.get("bound"), dict):  # written before the bound checks: simulated again
        return None
    return record if isinstance(draws, dict) and draws.get("L") == num_draws else None


def run_sbc(cfg: ExperimentConfig | dict[str, Any] | str | Path, out_dir: str | Path, sims: int, *,
            methods: Iterable[str] | None = None, max_sims: dict[str, int] | None = None,
            num_draws: int = DEFAULT_DRAWS, show_progress: bool | None = None,
            executor: Executor | None = None) -> Path:
    """Run (or resume) the SBC plan of ``cfg`` and write ``out_dir/sbc.json``.

    ``cfg`` is a validated config, a config mapping or a YAML file's path
    (:func:`kdbirl.config.as_config`). Each simulation is one task of ``executor``
    (default: serial, here); its record is written as it ends, so an interrupted
    or partly failed study resumes with only the missing simulations.

    Returns:
        The path of ``sbc.json``.

    Raises:
        ValueError: the config or the arguments are invalid, or ``out_dir`` is a file.
        TaskFailures: some simulations failed (each named ``KEY/sim-NNNNN``
            with its error); the others are saved and ``sbc.json`` is not written.
    """
    cfg = as_config(cfg)
    out = io.check_out_dir("out_dir", out_dir)
    plan = plan_sbc(cfg, sims, methods, max_sims)
    L = check_int("num_draws", num_draws, minimum=1)
    progress = cfg.show_progress if show_progress is None else show_progress
    digest = config_hash(cfg)
    digests = {key: record_digest(cfg, key) for key in {key for key, _ in plan}}
    io.set_aside_stale(out / "sbc.json", digest)
    done: dict[tuple[str, int], dict[str, Any]] = {}
    tasks, where = [], {}
    for key, i in plan:
        rec = _load_record(record_path(out, key, i), digests[key], L)
        if rec is not None:
            done[key, i] = rec
            continue
        task_id = f"{key}/sim-{i:05d}"
        where[task_id] = (key, i)
        tasks.append(Task(task_id, simulate, (cfg, key, i), {"num_draws": L}))

    def save(outcome: TaskOutcome) -> None:
        if outcome.ok:
            key, i = where[outcome.task_id]
            io.atomic_write_text(record_path(out, key, i), io.dumps_json({"config_hash": digests[key], "record": outcome.value}))
            done[key, i] = outcome.value

    first, tasks = train_amortised(tasks, where, save, show_progress=progress, desc=f"sbc {cfg.name}")
    outcomes = (executor or SerialExecutor()).run(tasks, on_done=save, show_progress=progress,
                                                  desc=f"sbc {cfg.name}", unit="sim")
    raise_failures(first + outcomes)
    records: dict[str, list[dict[str, Any]]] = {}
    for key, i in plan:
        records.setdefault(key, []).append(done[key, i])
    model, family = environment(cfg)
    prior_var = prior_variances(family)
    summary = {
        "format_version": SBC_FORMAT_VERSION,
        "config": cfg.model_dump(mode="json"),
        "config_hash": digest,
        "versions": package_versions(),
        "num_draws": L,
        "coverage_levels": list(COVERAGE_LEVELS),
        "methods": {key: summarize_method(recs, L, prior_var) for key, recs in records.items()},
    }
    target = out / "sbc.json"
    io.atomic_write_text(target, io.dumps_json(summary, indent=1))
    return target


def train_amortised(tasks: list[Task], where: dict[str, tuple[str, int]], save: Callable[[TaskOutcome], None],
                    *, show_progress: bool, desc: str) -> tuple[list[TaskOutcome], list[Task]]:
    """Run the first pending simulation of every amortised method key here, then give the
    others what it trained.

    An amortised method (NPE, NLE; :func:`is_amortised`) trains once per process and reuses the
    result (:mod:`kdbirl.reuse`), so a serial SBC trains once; on a process pool or Ray each
    worker would train its own copy. Here the first simulation of such a key runs in this
    process (its record carries the training's seconds, as a serial run's first one does), the
    memo results it asked for are pickled once (:meth:`~kdbirl.reuse.FixedCostMemo.snapshot`)
    and every other simulation of the key carries them to its worker (``simulate(trained=...)``),
    whose fit then reuses them. A result that cannot be kept (no digest, over the memo's size)
    is not in the snapshot, and a worker builds it as before. The records are the serial run's:
    every simulation's seeds are its own, and the training seed is a setting.

    Returns:
        The outcomes of the simulations run here (saved through ``save``), and the tasks left.
    """
    firsts: dict[str, int] = {}
    for j, task in enumerate(tasks):
        key = where[task.task_id][0]
        if key not in firsts and is_amortised(key):
            firsts[key] = j
    if not firsts:
        return [], tasks
    outcomes, shipped = [], {}
    for key, j in firsts.items():
        with SHARED.recording() as used:
            outcomes += SerialExecutor().run([tasks[j]], on_done=save, show_progress=show_progress,
                                             desc=f"{desc} ({key}: training)", unit="sim")
        shipped[key] = SHARED.snapshot(used) if outcomes[-1].ok else None
    rest = []
    for j, task in enumerate(tasks):
        key = where[task.task_id][0]
        if j in firsts.values():
            continue
        if shipped.get(key) is not None:
            task = Task(task.task_id, task.fn, task.args, {**task.kwargs, "trained": shipped[key]})
        rest.append(task)
    return outcomes, rest


def prior_variances(family: RewardFamily) -> dict[str, float]:
    """Prior variance of every continuous test quantity (Monte Carlo, fixed seed)."""
    theta = family.sample_prior(_PRIOR_MC, generator=torch.Generator().manual_seed(0))
    q = sbc_quantities(family, family.rewards(theta), theta)
    return {k: float(v.var()) for k, v in q.items() if k not in DISCRETE_QUANTITIES and k != "direction"}


HEADLINE_ORDER = ("direction", "argmax")
"""The quantity a method's table row shows first, when it has it (else the first parameter, else the
state reward with the largest prior variance)."""


def headline_quantity(quantities: Iterable[str], prior_var: dict[str, float] | None = None) -> str:
    names = list(quantities)
    for q in HEADLINE_ORDER:
        if q in names:
            return q
    first = next((q for q in names if q.startswith("theta")), None)
    if first is not None:
        return first
    var = prior_var or {}
    return max(names, key=lambda q: var.get(q, 0.0))


def summarize_method(records: list[dict[str, Any]], num_draws: int, prior_var: dict[str, float]) -> dict[str, Any]:
    """The ``sbc.json`` entry of one method: ranks and tests of every quantity.

    Per quantity: ``ranks`` (one per simulation, in simulation order),
    ``chi_square`` (statistic, dof, p, bin counts), ``ecdf`` (p-value,
    whether inside the 95 % band, and the band), ``coverage`` at
    :data:`COVERAGE_LEVELS` and ``contraction`` (``1 - mean posterior variance /
    prior variance``; for ``direction`` the mean resultant length of the draws).
    """
    records = sorted(records, key=lambda r: r["sim"])
    names = list(records[0]["ranks"])
    quantities: dict[str, Any] = {}
    for name in names:
        ranks = torch.tensor([r["ranks"][name] for r in records])
        chi = chi_square_test(ranks, num_draws)
        ecdf = ecdf_test(ranks, num_draws)
        entry: dict[str, Any] = {
            "ranks": ranks.tolist(),
            "chi_square": {"statistic": chi.statistic, "dof": chi.dof, "p": chi.p_value, "counts": list(chi.counts)},
            "ecdf": {"p": ecdf.p_value, "inside": ecdf.inside, "gamma": ecdf.gamma, "z": list(ecdf.z),
                     "diff": list(ecdf.ecdf_diff), "lower": list(ecdf.lower), "upper": list(ecdf.upper)},
            "coverage": coverage_from_ranks(ranks, num_draws),
        }
        if name == "direction":
            entry["contraction"] = float(np.mean([r["resultant_length"] for r in records]))
            entry["contraction_kind"] = "mean resultant length"
        elif name in prior_var and all(name in r["posterior_var"] for r in records):
            post = float(np.mean([r["posterior_var"][name] for r in records]))
            entry["contraction"] = 1.0 - post / prior_var[name] if prior_var[name] > 0 else float("nan")
            entry["contraction_kind"] = "1 - posterior variance / prior variance"
        quantities[name] = entry
    rewards = [n for n in names if n.startswith("reward[")]
    out = {
        "method": records[0]["method"],
        "sims": len(records),
        "seconds_per_sim": float(np.mean([r["seconds"] for r in records])),
        **fixed_and_per_posterior_seconds(records),
        "effective_draws_min": float(min(r["draws"]["effective"] for r in records)),
        "draws_source": records[0]["draws"]["source"],
        "headline": headline_quantity(names, prior_var),
        "reward_chi_square_p_min": min(quantities[n]["chi_square"]["p"] for n in rewards) if rewards else None,
        "quantities": quantities,
    }
    if all("bound" in r for r in records):
        out["bound_validity"] = bound_validity([r["bound"] for r in records])
    return out


def bound_validity(checks: list[dict[str, Any]]) -> dict[str, Any]:
    """Per ``delta``: the share of simulations whose true EVD lies under the bound (``fraction``), the
    share of finite bounds, and the mean finite bound beside the mean true EVD (records of :func:`bound_checks`)."""
    deltas = checks[0]["deltas"]
    out: dict[str, Any] = {"deltas": deltas, "sims": len(checks), "fraction": {}, "finite": {}, "mean_bound": {},
                           "mean_true_evd": float(np.mean([c["true_evd"] for c in checks]))}
    for j, delta in enumerate(deltas):
        values = [c["values"][j] for c in checks if c["values"][j] is not None]
        out["fraction"][str(delta)] = float(np.mean([c["holds"][j] for c in checks]))
        out["finite"][str(delta)] = len(values) / len(checks)
        out["mean_bound"][str(delta)] = float(np.mean(values)) if values else None
    return out


def fixed_and_per_posterior_seconds(records: list[dict[str, Any]]) -> dict[str, float]:
    """``fixed_s``: the seconds all simulations together spent building what does not depend on
    the expert's data (the method's ``data`` and ``fit`` timings: an amortised method's one
    training, KD-BIRL's training set and calibration in every simulation); ``sample_s``: the
    mean seconds of one posterior's ``sample`` step. Empty for records without timings."""
    timed = [r["timings"] for r in records if isinstance(r.get("timings"), dict)]
    if len(timed) != len(records) or not timed:
        return {}
    return {"fixed_s": float(sum(t.get("data", 0.0) + t.get("fit", 0.0) for t in timed)),
            "sample_s": float(np.mean([t.get("sample", 0.0) for t in timed]))}


def load_sbc(path: str | Path) -> dict[str, Any]:
    """Read an ``sbc.json`` (or the folder holding one), checking its format."""
    return io.load_versioned_json(path, filename="sbc.json", kind="sbc", version=SBC_FORMAT_VERSION,
                                  hint="run `kdbirl sbc` first")


__all__ = [
    "BOUND_DELTAS", "DEFAULT_DRAWS", "PosteriorDraws", "SBC_FORMAT_VERSION", "bound_checks", "bound_validity",
    "check_sbc_config", "is_amortised", "is_point_estimate", "load_sbc", "plan_sbc",
    "posterior_draws", "prior_variances", "ranks_with_ties", "record_path", "run_sbc", "simulate",
    "simulation_seeds", "summarize_method", "sbc_quantities", "train_amortised",
]
