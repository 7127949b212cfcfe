"""The evaluation harness: one config, every method, identical environments
and expert demonstrations per seed, one ``results.json``.

Each finished (sweep value, seed) run is written atomically to
``DIR/runs/<run id>.json`` as soon as it ends; ``results.json`` is written
atomically once every run is there. A run killed half-way therefore leaves
no ``results.json``, and running the same config again skips the runs
already written (their config hash must match) and completes.
The format of ``results.json`` is documented in ``configs/README.md``.

Size: one config's whole path from inputs to the results file (inputs, the run, its record and
digest, the decisions hook, resumption) reads top to bottom here; the parts other modules share
(the methods, metrics, decision rounds, executors, files) live in theirs.
"""
from __future__ import annotations

import hashlib
import json
import platform
import time
from contextlib import nullcontext
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import torch

from kdbirl import io, metrics
from kdbirl.config import ConfigError, ExperimentConfig, as_config
from kdbirl.demos import Demonstrations, agent_policy
from kdbirl.mdp.model import TabularMDP
from kdbirl.envs.registry import Environment, make_env
from kdbirl.executors import Executor, SerialExecutor, Task, TaskOutcome, raise_failures
from kdbirl.methods import Problem, get_method
from kdbirl.posterior import Posterior
from kdbirl.reuse import reusing
from kdbirl.rewards import RewardFamily, make_reward_family
from kdbirl.metrics.reference import attach_exact_reference

RESULTS_FORMAT_VERSION = 1
REUSED_TIMINGS = ("data_reused", "fit_reused")
"""``runtime_s`` keys: seconds a method did not spend because it reused a result built
before in the process (KD-BIRL's training set and calibration, :mod:`kdbirl.reuse`),
as that result took to build. ``data + data_reused`` is what the phase costs alone."""


def standalone_seconds(runtime: dict[str, float], phase: str) -> float:
    """A method's ``runtime_s[phase]`` as it would be without reuse (``total``: with all of it).

    Adds back what :data:`REUSED_TIMINGS` says the method reused (nothing for other methods).
    """
    if phase == "total":
        return runtime["total"] + sum(runtime.get(k, 0.0) for k in REUSED_TIMINGS)
    return runtime.get(phase, 0.0) + runtime.get(f"{phase}_reused", 0.0)


def package_versions() -> dict[str, str]:
    """Versions of python and the packages behind a result file."""
    out = {"python": platform.python_version()}
    for pkg in ("kdbirl", "torch", "pyro-ppl", "gymnasium", "numpy", "pydantic"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


_UNHASHED_DEFAULTS = {"demos": {"expert_trajectories": None}, "env": {"demo_start": None},
                     "metrics": {"reference": "none", "reference_resolution": 101, "reference_chains": 64,
                                 "reference_draws": 400}}
"""Settings added after results were saved: left out of the hash at these values, so the
runs saved before them still match their configs."""


def config_hash(cfg: ExperimentConfig) -> str:
    """What the results of ``cfg`` depend on, hashed: the validated config and ``demos.file``'s
    bytes (an edited demonstrations file is new input: the runs of the old one are not reused)."""
    return hashlib.sha256(json.dumps(_hashed_config(cfg), sort_keys=True).encode()).hexdigest()[:16]


def resolved_settings(cfg: ExperimentConfig) -> dict[str, dict[str, Any]]:
    """Every method's settings as its run uses them: the config's keys with the defaults of this
    release filled in (``{key: settings}``, JSON-ready). A config names only what it changes, so a
    default that changed between releases (``calibration_truths`` did) changes this, not the config."""
    return {key: settings.model_dump(mode="json") for key, settings in cfg.method_settings().items()}


def run_digest(cfg: ExperimentConfig, seed: int) -> str:
    """SHA-256 (hex) of what one run depends on: its variant's config (as :func:`config_hash` sees
    it, ``show_progress`` left out), every method's settings with this release's defaults
    (:func:`resolved_settings`), and its seed, from which every seed of its data derives (the
    truth drawn from the prior, the expert's pairs, the held-out pairs, each method's). Each run
    record carries it as ``run_sha256``; a saved record whose digest is not its run's is run again,
    so a run saved before a method's default changed is not reused after it. (Code changes that no
    setting names, such as a new solver, are not seen: delete the folder to redo such runs.)"""
    data = _hashed_config(cfg)
    data.pop("show_progress", None)
    content = {"config": data, "seed": seed, "settings": resolved_settings(cfg)}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _hashed_config(cfg: ExperimentConfig) -> dict[str, Any]:
    data = cfg.model_dump(mode="json")
    if data.get("decisions") is None:  # a block added later: configs without one hash as before it
        data.pop("decisions", None)
    for section, defaults in _UNHASHED_DEFAULTS.items():
        for key, value in defaults.items():
            if data[section].get(key, value) == value:
                data[section].pop(key, None)
    file = data["demos"].get("file")
    if file is not None and Path(file).is_file():
        data["demos"]["file_sha256"] = hashlib.sha256(Path(file).read_bytes()).hexdigest()
    return data


def reward_family(cfg: ExperimentConfig, model) -> RewardFamily:
    """The config's reward family on ``model`` (its prior box unless the family's default).

    Raises:
        ValueError: a setting the feature kind or the prior box rejects, naming its key.
    """
    prior = cfg.reward.prior
    try:
        return make_reward_family(cfg.reward.family, model, prior.low if prior else None,
                                  prior.high if prior else None, features=cfg.reward.feature_spec())
    except ValueError as exc:  # the family names its own argument ``prior``; in a config it is ``reward.prior``
        if str(exc).startswith("prior"):
            raise ValueError(f"reward.{exc}") from None
        raise


def true_reward(cfg: ExperimentConfig, model, family: RewardFamily, *, seed: int = 0,
                environment: Environment | None = None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``(reward [S], true parameters [d] or None)`` of a config; ``(None, None)``
    when there is no true reward (the expert is logged or a shipped policy).

    ``reward.true: sample`` draws the parameters from the family's prior with
    a generator seeded by ``seed`` (the run's), so every method of a run sees
    one truth and every seed its own.

    Raises:
        ConfigError: ``reward.true`` does not have one value per parameter of
            the family (checked here for families whose size only the
            environment knows).
    """
    r = cfg.reward
    if r.target is not None:
        cell = (environment or make_env(cfg.env.name, cfg.env.settings())).cell_index(tuple(r.target))
        reward = torch.zeros(model.n_states, dtype=torch.float64)
        reward[cell] = 1.0
        return reward, reward.clone()
    if r.true is None:
        return None, None
    if r.true == "sample":
        theta = family.sample_prior(1, generator=torch.Generator().manual_seed(seed))[0]
    else:
        if len(r.true) != family.dim:
            raise ConfigError("reward.true", len(r.true), f"{family.dim} values (one per parameter of the "
                              f"{family.name} family on {cfg.env.name})")
        theta = torch.tensor(r.true, dtype=torch.float64)
    return family.rewards(theta), theta


@dataclass(frozen=True)
class RunInputs:
    """What one seed of a config runs on: the environment, its model and reward
    family, the truth (if any) and the expert's demonstrations."""

    environment: Environment
    model: TabularMDP
    family: RewardFamily
    reward: torch.Tensor | None
    """``[S]`` true reward, or ``None`` (logged or shipped expert)."""
    true_params: torch.Tensor | None
    horizon: int
    expert: Demonstrations
    """The pairs every method sees."""
    heldout: Demonstrations | None
    """Pairs of the same expert no method sees (behaviour evaluation), or ``None``."""
    expert_s: float


def _logged_expert(cfg: ExperimentConfig, environment: Environment) -> tuple[Demonstrations, Demonstrations | None]:
    """The file's (or Minari dataset's) demonstrations; without a true reward the last
    fifth of its episodes (at least one, when there are two or more) is held out."""
    from kdbirl.demos_io import load_demonstrations, load_minari

    model = environment.model()
    if cfg.demos.file is not None:
        logged = load_demonstrations(cfg.demos.file, n_states=model.n_states, n_actions=model.n_actions)
    else:
        logged = load_minari(cfg.demos.minari, n_states=model.n_states, n_actions=model.n_actions)
    task = environment.control_task()
    if task is not None and logged.observations is not None:  # a control task discretises observations
        logged.check_for(obs_dim=task.grid.low.shape[0])
        nxt = logged.next_observations
        pairs = logged.to_demonstrations(model.n_states, model.n_actions, states=task.states_of(logged.observations),
                                         next_states=None if nxt is None else task.states_of(nxt))
    else:
        pairs = logged.to_demonstrations(model.n_states, model.n_actions)
    pairs.validate_for(model.n_states, model.n_actions)
    episodes = pairs.trajectory_ids.unique_consecutive()
    if cfg.reward.true is not None or cfg.reward.target is not None or episodes.numel() < 2:
        return pairs, None
    n_out = max(1, episodes.numel() // 5)
    out = torch.isin(pairs.trajectory_ids, episodes[-n_out:])
    return pairs.subset(~out), pairs.subset(out)


def run_inputs(cfg: ExperimentConfig, seed: int) -> RunInputs:
    """Build the environment, family, truth and expert data of one seed.

    The expert is, in this order: the file ``demos.file`` or Minari dataset ``demos.minari``; the environment's
    shipped policy ``demos.expert`` (held-out pairs from an independent
    stream); the ``demos.agent`` for the true reward.
    """
    environment = make_env(cfg.env.name, cfg.env.settings())
    model = environment.model()
    family = reward_family(cfg, model)
    reward, true_params = true_reward(cfg, model, family, seed=seed, environment=environment)
    d = cfg.demos
    t0 = time.perf_counter()
    heldout = None
    if d.logged:
        expert, heldout = _logged_expert(cfg, environment)
    elif d.expert is not None:
        policy = environment.behaviour_policy(d.expert)
        expert = environment.expert_demonstrations(policy, d.expert_pairs, seed=seed)
        if reward is None:
            heldout = environment.expert_demonstrations(policy, d.expert_pairs, seed=seed + 1_000_003)
    else:
        expert = _simulated_expert(cfg, environment, model, reward, seed)
    return RunInputs(environment, model, family, reward, true_params, environment.horizon, expert, heldout,
                     time.perf_counter() - t0)


def check_inputs(cfg: ExperimentConfig) -> None:
    """Build every variant's inputs (first seed) and check every method on them (``Method.check``): bad input
    (a reward of the wrong length, a bad demonstrations row, a grid too large) is one ``ValueError`` first."""
    for value in [None] if cfg.sweep is None else cfg.sweep.values:
        c = cfg if value is None else cfg.with_sweep_value(value)
        try:
            inputs = run_inputs(c, cfg.seeds[0])
            if (c.decisions is not None and c.decisions.query_rounds > 0
                    and inputs.environment.control_task() is not None):
                raise ValueError(f"decisions.query_rounds: got {c.decisions.query_rounds}, expected 0 on a control task")
            check_methods(c, _problem(c, inputs.model, inputs.family, inputs.expert, inputs.horizon,
                                      inputs.environment))
        except ValueError as exc:
            if value is None:
                raise
            raise ValueError(f"{exc} {cfg.sweep_variant(value)}") from None


def check_methods(cfg: ExperimentConfig, problem: Problem, keys: list[str] | None = None) -> None:
    """:meth:`~kdbirl.methods.Method.check` of every methods key (or ``keys``) on ``problem`` (``methods.<key>...``)."""
    for key, settings in cfg.method_settings().items():
        try:
            if keys is None or key in keys:
                get_method(key.split("@", 1)[0])(settings).check(problem)
        except ValueError as exc:
            raise ValueError(f"methods.{key}.{exc}") from None



def _scalars(d: dict[str, Any]) -> dict[str, Any]:
    """JSON-ready diagnostics: scalars and short lists (long traces are thinned)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, (int, float, str, bool)) or v is None:
            out[k] = v
        elif isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
            out[k] = v if len(v) <= 64 else v[:: max(1, len(v) // 64)]
    return out


def environment(cfg: ExperimentConfig) -> tuple[TabularMDP, RewardFamily]:
    """The tabular model and the reward family (with its prior box) of a config's environment."""
    model = make_env(cfg.env.name, cfg.env.settings()).model()
    return model, reward_family(cfg, model)


def _problem(cfg: ExperimentConfig, model: TabularMDP, family: RewardFamily, expert: Demonstrations,
             horizon: int, env: Environment | None = None) -> Problem:
    """The :class:`Problem` every method of ``cfg`` sees for ``expert`` (with ``env``'s control task, if any)."""
    d = cfg.demos
    return Problem(model, family, expert, horizon, d.agent, d.alpha,
                   *(None if v == "auto" else v for v in (d.training_pairs, d.training_rewards)),
                   simulator=None if env is None else env.control_task())


def _simulated_expert(cfg: ExperimentConfig, env: Environment, model: TabularMDP, reward: torch.Tensor,
                      seed: int) -> Demonstrations:
    """``demos.expert_pairs`` pairs (or ``demos.expert_trajectories`` whole trajectories) of the
    ``demos.agent`` for ``reward [S]``, as every run draws them."""
    d = cfg.demos
    if d.expert_trajectories is not None or env.control_task() is not None:
        return env.agent_demonstrations(reward, d.agent, d.alpha, seed=seed, n_trajectories=d.expert_trajectories,
                                        n_pairs=None if d.expert_trajectories is not None else d.expert_pairs)
    return env.expert_demonstrations(agent_policy(model, reward, d.agent, d.alpha), d.expert_pairs, seed=seed)


def make_problem(cfg: ExperimentConfig, model: TabularMDP, family: RewardFamily, reward: torch.Tensor,
                 seed: int) -> tuple[Problem, float]:
    """The expert's data for ``reward [S]`` under ``cfg`` (agent, horizon, pairs) exactly as
    :func:`run_inputs` simulates it, as every method sees it; also the seconds it took.
    (Simulation-based calibration draws its truths and data through this.)"""
    env = make_env(cfg.env.name, cfg.env.settings())
    t0 = time.perf_counter()
    expert = _simulated_expert(cfg, env, model, reward, seed)
    return _problem(cfg, model, family, expert, env.horizon, env), time.perf_counter() - t0


def fit_methods(cfg: ExperimentConfig, problem: Problem, seed: int, *,
                show_progress: bool = True) -> tuple[dict[str, Posterior], dict[str, float]]:
    """Every method of ``cfg`` on ``problem``: ``(posteriors, wall seconds)`` per methods key."""
    posteriors: dict[str, Posterior] = {}
    totals: dict[str, float] = {}
    for key, settings in cfg.method_settings().items():
        method = get_method(key.split("@", 1)[0])(settings)
        t1 = time.perf_counter()
        posteriors[key] = method.fit(problem, seed=seed, show_progress=show_progress)
        totals[key] = time.perf_counter() - t1
    return posteriors, totals


def run_one(cfg: ExperimentConfig, seed: int, *, show_progress: bool = True) -> dict[str, Any]:
    """One seed of one config: expert data, every method, every metric.

    The entry's ``run_s`` is the wall time of the whole run (inputs, every
    method and every metric); each method's ``runtime_s`` splits its part.
    """
    t0 = time.perf_counter()
    entry = _run_entry(cfg, seed, show_progress)
    entry["run_s"] = time.perf_counter() - t0
    return entry


def _truth_on_boundary(family: Any, true_params: Any) -> bool | None:
    """Whether a true parameter lies on a face of the family's prior box (``None`` without true
    parameters): there no central credible interval of a posterior inside the box holds it, so the
    plain coverage of such a run measures the truth's place, not the posterior (the report's summary
    leaves it out; Figure 3's truth, 1 at the target and 0 elsewhere, is a vertex of ``[0, 1]^16``)."""
    if true_params is None:
        return None
    theta = torch.as_tensor(true_params, dtype=torch.float64).reshape(-1)
    if theta.shape[0] != family.dim:
        return None
    tol = 1e-12 * (1.0 + torch.maximum(family.low.abs(), family.high.abs()))
    return bool(((theta - family.low).abs() <= tol).any() or ((family.high - theta).abs() <= tol).any())


def _run_entry(cfg: ExperimentConfig, seed: int, show_progress: bool) -> dict[str, Any]:
    inputs = run_inputs(cfg, seed)
    model, family, reward, true_params = inputs.model, inputs.family, inputs.reward, inputs.true_params
    horizon, expert, expert_s = inputs.horizon, inputs.expert, inputs.expert_s
    problem = _problem(cfg, model, family, expert, horizon, inputs.environment)
    posteriors, totals = fit_methods(cfg, problem, seed, show_progress=show_progress)
    if reward is None:  # no true reward: the behaviour evaluation
        from kdbirl.behaviour import behaviour_entry

        return _with_decisions(cfg, seed, inputs, posteriors,
                               behaviour_entry(cfg.demos.expert, cfg.demos.alpha, seed, inputs, posteriors, totals))
    reference = next((p for p in posteriors.values() if p.weights is not None), None)
    entry: dict[str, Any] = {
        "seed": seed,
        # grid cells for the report's maps; other environments' coordinates are not cells
        "state_coords": model.state_coords.long().tolist() if inputs.environment.name == "gridworld" else None,
        "true_reward": reward.tolist(),
        "true_params": None if true_params is None else true_params.tolist(),
        "truth_on_prior_boundary": _truth_on_boundary(family, true_params),
        "expert_pairs": torch.stack([expert.states, expert.actions], 1).tolist(),
        "expert_data_s": expert_s,
        "feature_names": inputs.environment.feature_names() if family.basis is not None else None,
        "methods": {},
    }
    t_truth = time.perf_counter()
    metrics.truth_returns(model, reward)  # the truth's references, once per run, not one method's cost
    entry["truth_metrics_s"] = time.perf_counter() - t_truth
    for key, post in posteriors.items():
        ref = reference if reference is not None and post is not reference else None
        t2 = time.perf_counter()
        m = metrics.summarize(model, reward, post, true_params=true_params if family.basis is not None else None,
                              reference=ref, max_samples=cfg.metrics.posterior_evd_samples,
                              posterior_evd_rel_se=cfg.metrics.posterior_evd_rel_se,
                              up_to_scale=family.reward_metric == "cosine")
        metrics_s = time.perf_counter() - t2
        t = post.timings
        rec: dict[str, Any] = {
            "method": post.method,
            "metrics": m,
            "runtime_s": {"data": t.get("data", 0.0), "fit": t.get("fit", 0.0), "sample": t.get("sample", 0.0),
                          "total": totals[key], "metrics": metrics_s,
                          **{k: t[k] for k in REUSED_TIMINGS if k in t}},
            "posterior_mean_reward": post.mean_reward.tolist(),
            "posterior_std_reward": post.std_reward.tolist(),
            "diagnostics": _scalars(post.diagnostics),
        }
        if post.mean_params is not None:
            rec["posterior_mean_params"] = post.mean_params.tolist()
            if family.basis is not None:  # a few parameters: their central 90 % intervals
                lo, hi = post.param_interval(0.9)
                rec["posterior_interval_params"] = [lo.tolist(), hi.tolist()]
        if "policy" in post.extras:
            rec["policy"] = post.extras["policy"].long().tolist()
        if post.weights is not None and post.param_samples is not None and post.param_samples.shape[1] == 2:
            n = int(round(post.weights.numel() ** 0.5))
            rec["grid"] = {"axes": [post.param_samples.reshape(n, n, 2)[:, 0, 0].tolist(),
                                    post.param_samples.reshape(n, n, 2)[0, :, 1].tolist()],
                           "probs": post.weights.reshape(n, n).tolist()}
        entry["methods"][key] = rec
    task = inputs.environment.control_task()
    if task is not None:  # AVRIL's protocol: the apprentices act in the continuous task
        from kdbirl.envs.control_eval import control_study

        t3 = time.perf_counter()
        study = control_study(task, reward, {k: p.mean_reward for k, p in posteriors.items()}, horizon=horizon,
                              agent=cfg.demos.agent, alpha=cfg.demos.alpha)
        study["expert_trajectories"] = int(expert.trajectory_ids.unique().numel())
        study["seconds"] = time.perf_counter() - t3
        entry["state_grid"] = study.pop("state_grid")
        entry["control"] = study
    entry = attach_exact_reference(cfg, inputs, posteriors, entry, seed=seed)  # metrics.reference: exact
    return _with_decisions(cfg, seed, inputs, posteriors, entry)


def _with_decisions(cfg: ExperimentConfig, seed: int, inputs: RunInputs, posteriors: dict[str, Posterior],
                    entry: dict[str, Any]) -> dict[str, Any]:
    """``entry`` with each method's ``decisions`` record (:mod:`kdbirl.decision_runs`), if the config asks."""
    if cfg.decisions is None:
        return entry
    from kdbirl.decision_runs import add_decisions

    return add_decisions(cfg, seed, inputs, posteriors, entry, lambda pairs: _problem(
        cfg, inputs.model, inputs.family, pairs, inputs.horizon, inputs.environment))


def _plan(cfg: ExperimentConfig) -> list[tuple[str, ExperimentConfig, Any, int]]:
    """``(run id, config, sweep value, seed)`` for every run of a config."""
    variants = [(None, cfg)] if cfg.sweep is None else [(v, cfg.with_sweep_value(v)) for v in cfg.sweep.values]
    plan = []
    for value, c in variants:
        for seed in cfg.seeds:
            rid = f"seed-{seed}" if value is None else f"{cfg.sweep.key}={value}-seed-{seed}"  # type: ignore[union-attr]
            plan.append((rid, c, value, seed))
    return plan


def run_task(cfg: ExperimentConfig, seed: int, sweep: dict[str, Any] | None, show_progress: bool,
             reuse: bool = True) -> dict[str, Any]:
    """One planned run as an executor task (module level, so workers can import it).

    KD-BIRL's training sets and tempering powers are reused within the process
    (:mod:`kdbirl.reuse`): a sweep value that leaves them unchanged, or a second
    KD-BIRL variant of the run, takes the ones built before (same results; the
    seconds saved are in ``runtime_s``'s ``data_reused`` and ``fit_reused``); ``reuse=False``
    builds everything afresh.
    """
    with reusing() if reuse else nullcontext():
        entry = run_one(cfg, seed, show_progress=show_progress)
    if sweep is not None:
        entry["sweep"] = sweep
    return entry


def _saved_run(path: Path, digests: set[str], run_sha256: str) -> dict[str, Any] | None:
    """The run stored at ``path`` if written for one of these config hashes and for this run
    (:func:`run_digest`; torn, foreign or another run's: ``None``, redone). A record of a release
    before the run digests has none: its config hash vouches for it, and it gets its digest."""
    saved = io.read_json_object(path) or {}
    run = saved.get("run")
    if saved.get("config_hash") not in digests or not isinstance(run, dict):
        return None
    if run.setdefault("run_sha256", run_sha256) != run_sha256:
        return None
    return run


def run_experiment(cfg: ExperimentConfig | dict[str, Any] | str | Path, out_dir: str | Path, *,
                   show_progress: bool | None = None, executor: Executor | None = None,
                   reuse: bool = True) -> Path:
    """Run every (sweep value, seed) of ``cfg`` and write ``out_dir/results.json``.

    ``cfg`` is a validated config, a config mapping or a YAML file's path (:func:`kdbirl.config.as_config`).
    Each run is one task of ``executor`` (default: serial, in this process).
    Finished runs are saved as they end; runs already saved are skipped.
    ``reuse``: KD-BIRL's training sets and calibrations are reused across the runs
    a process (or worker) does (:func:`run_task`); the results are the same either way.

    Returns:
        The path of ``results.json``.

    Raises:
        ValueError: the config does not validate, its inputs are invalid, or ``out_dir``
            is a file (nothing is run then).
        TaskFailures: some runs failed (each with its run id and error); the
            others are saved and ``results.json`` is not written, so a rerun
            redoes only the failed runs.
    """
    started = time.perf_counter()
    cfg = as_config(cfg)
    out = io.check_out_dir("out_dir", out_dir)
    progress = cfg.show_progress if show_progress is None else show_progress
    executor = executor or SerialExecutor()
    digest = config_hash(cfg)  # runs saved with the progress bars on or off are the same runs:
    reusable = {digest, config_hash(cfg.model_copy(update={"show_progress": not cfg.show_progress}))}
    runs_dir = out / "runs"
    done: dict[str, dict[str, Any]] = {}
    tasks = []
    plan = _plan(cfg)
    check_inputs(cfg)
    io.set_aside_stale(out / "results.json", reusable)
    run_sha256 = {rid: run_digest(c, seed) for rid, c, _, seed in plan}
    for rid, c, value, seed in plan:
        saved = _saved_run(runs_dir / f"{rid}.json", reusable, run_sha256[rid])
        if saved is not None:
            done[rid] = saved
            continue
        sweep = None if value is None else {"key": cfg.sweep.key, "value": value}  # type: ignore[union-attr]
        # one bar over all runs: a run's own bars only when runs go one by one here
        tasks.append(Task(rid, run_task, (c, seed, sweep, progress and isinstance(executor, SerialExecutor), reuse)))

    def save(outcome: TaskOutcome) -> None:
        if outcome.ok:
            outcome.value["run_sha256"] = run_sha256[outcome.task_id]
            io.atomic_write_text(runs_dir / f"{outcome.task_id}.json",
                                 io.dumps_json({"config_hash": digest, "run": outcome.value}))
            done[outcome.task_id] = outcome.value

    raise_failures(executor.run(tasks, on_done=save, show_progress=progress, desc=cfg.name, unit="run"))
    entries = [done[rid] for rid, *_ in plan]
    first = entries[0]
    results = {
        "format_version": RESULTS_FORMAT_VERSION,
        "config": cfg.model_dump(mode="json"),
        "config_hash": digest,
        "versions": package_versions(),
        "env": {"name": cfg.env.name, "state_coords": first["state_coords"], "size": getattr(cfg.env, "size", None)},
        "runs": entries,
        # this invocation's wall time, executor included (runs saved by an earlier one are not in it)
        "wall_s": time.perf_counter() - started,
        "executor": type(executor).__name__,
    }
    target = out / "results.json"
    io.atomic_write_text(target, io.dumps_json(results, indent=1))
    return target


def load_results(path: str | Path) -> dict[str, Any]:
    """Read a ``results.json`` (or its folder), checking its format; a missing one's error counts the saved runs."""
    folder = Path(path) if Path(path).is_dir() else Path(path).parent if Path(path).name == "results.json" else None
    saved = sorted((folder / "runs").glob("*.json")) if folder is not None and (folder / "runs").is_dir() else []
    hint = (f"{len(saved)} finished run(s) in {str(folder / 'runs')!r} but no results yet: run `kdbirl run` "
            f"with the same config and --out {str(folder)!r} again to finish" if saved else "run `kdbirl run` first")
    return io.load_versioned_json(path, filename="results.json", kind="results", version=RESULTS_FORMAT_VERSION,
                                  hint=hint)


HOST_FIELDS = ("versions", "executor")
"""Top-level ``results.json`` fields that describe the machine or the invocation, not the experiment."""


def comparable_results(data: Any) -> Any:
    """``results.json`` (or a part of it) without timings and host fields.

    Equal configs and seeds give equal comparable results on every executor;
    only wall times (keys ending in ``_s`` or naming seconds, such as
    ``runtime_s``, ``expert_data_s``, ``steps_per_second``) and the host's
    package versions may differ. NaN becomes the text ``"NaN"`` so that
    ``==`` compares two results as wholes (NaN is unequal to itself).
    """
    if isinstance(data, float) and data != data:
        return "NaN"
    if isinstance(data, dict):
        return {k: comparable_results(v) for k, v in data.items()
                if not (k.endswith("_s") or "second" in k or k in HOST_FIELDS)}
    if isinstance(data, list):
        return [comparable_results(v) for v in data]
    return data
