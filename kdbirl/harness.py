"""The evaluation harness: one config, every method, identical environments
and expert demonstrations per seed, one ``results.json``.

Each finished (sweep value, seed) run is written atomically to
``DIR/runs/<run id>.json`` as soon as it ends; ``results.json`` is written
atomically once every run is there. A run killed half-way therefore leaves
no ``results.json``, and running the same config again skips the runs
already written (their config hash must match) and completes.
The format of ``results.json`` is documented in ``configs/README.md``.
"""
from __future__ import annotations

import hashlib
import json
import platform
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import torch

from kdbirl import io, metrics
from kdbirl.config import ExperimentConfig
from kdbirl.demos import expert_demonstrations
from kdbirl.envs import gridworld_model
from kdbirl.envs.mdp import TabularMDP
from kdbirl.executors import Executor, SerialExecutor, Task, TaskOutcome, raise_failures
from kdbirl.methods import Problem, get_method
from kdbirl.posterior import Posterior
from kdbirl.rewards import RewardFamily, make_reward_family

RESULTS_FORMAT_VERSION = 1


def package_versions() -> dict[str, str]:
    """Versions of python and the packages behind a result file."""
    out = {"python": platform.python_version()}
    for pkg in ("kdbirl", "torch", "pyro-ppl", "gymnasium", "numpy", "pydantic"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def config_hash(cfg: ExperimentConfig) -> str:
    return hashlib.sha256(json.dumps(cfg.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()[:16]


def true_reward(cfg: ExperimentConfig, model, family) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(reward [S], true parameters [d] or None)`` of a config."""
    r = cfg.reward
    if r.target is not None:
        reward = torch.zeros(model.n_states, dtype=torch.float64)
        reward[r.target[0] * cfg.env.size + r.target[1]] = 1.0
        return reward, reward.clone()
    theta = torch.tensor(r.true, dtype=torch.float64)
    return family.rewards(theta), theta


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
    """The tabular model and the reward family (with its prior box) of a config."""
    env = cfg.env
    model = gridworld_model(env.size, slip=env.slip, gamma=env.gamma)
    prior = cfg.reward.prior
    family = make_reward_family(cfg.reward.family, model, prior.low if prior else None, prior.high if prior else None)
    return model, family


def make_problem(cfg: ExperimentConfig, model: TabularMDP, family: RewardFamily, reward: torch.Tensor,
                 seed: int) -> tuple[Problem, float]:
    """The expert's data for ``reward [S]`` under ``cfg`` (agent, horizon, pairs), as
    every method sees it; also the seconds it took to generate."""
    horizon = cfg.env.horizon or 2 * cfg.env.size
    t0 = time.perf_counter()
    expert = expert_demonstrations(model, reward, cfg.demos.expert_pairs, horizon=horizon, agent=cfg.demos.agent,
                                   alpha=cfg.demos.alpha, seed=seed)
    expert_s = time.perf_counter() - t0
    problem = Problem(model, family, expert, horizon, cfg.demos.agent, cfg.demos.alpha,
                      cfg.demos.training_pairs, cfg.demos.training_rewards)
    return problem, expert_s


def run_one(cfg: ExperimentConfig, seed: int, *, show_progress: bool = True) -> dict[str, Any]:
    """One seed of one config: expert data, every method, every metric."""
    model, family = environment(cfg)
    reward, true_params = true_reward(cfg, model, family)
    problem, expert_s = make_problem(cfg, model, family, reward, seed)
    expert = problem.expert
    posteriors: dict[str, Posterior] = {}
    totals: dict[str, float] = {}
    for key, settings in cfg.method_settings().items():
        method = get_method(key.split("@", 1)[0])(settings)
        t1 = time.perf_counter()
        posteriors[key] = method.fit(problem, seed=seed, show_progress=show_progress)
        totals[key] = time.perf_counter() - t1
    reference = next((p for p in posteriors.values() if p.weights is not None), None)
    entry: dict[str, Any] = {
        "seed": seed,
        "state_coords": model.state_coords.long().tolist(),
        "true_reward": reward.tolist(),
        "true_params": None if true_params is None else true_params.tolist(),
        "expert_pairs": torch.stack([expert.states, expert.actions], 1).tolist(),
        "expert_data_s": expert_s,
        "methods": {},
    }
    for key, post in posteriors.items():
        ref = reference if reference is not None and post is not reference else None
        m = metrics.summarize(model, reward, post, true_params=true_params if cfg.reward.family == "linear" else None,
                              reference=ref)
        t = post.timings
        rec: dict[str, Any] = {
            "method": post.method,
            "metrics": m,
            "runtime_s": {"data": t.get("data", 0.0), "fit": t.get("fit", 0.0), "sample": t.get("sample", 0.0),
                          "total": totals[key]},
            "posterior_mean_reward": post.mean_reward.tolist(),
            "posterior_std_reward": post.std_reward.tolist(),
            "diagnostics": _scalars(post.diagnostics),
        }
        if post.mean_params is not None:
            rec["posterior_mean_params"] = post.mean_params.tolist()
        if "policy" in post.extras:
            rec["policy"] = post.extras["policy"].long().tolist()
        if post.weights is not None and post.param_samples is not None and post.param_samples.shape[1] == 2:
            n = int(round(post.weights.numel() ** 0.5))
            rec["grid"] = {"axes": [post.param_samples.reshape(n, n, 2)[:, 0, 0].tolist(),
                                    post.param_samples.reshape(n, n, 2)[0, :, 1].tolist()],
                           "probs": post.weights.reshape(n, n).tolist()}
        entry["methods"][key] = rec
    return entry


def _plan(cfg: ExperimentConfig) -> list[tuple[str, ExperimentConfig, Any, int]]:
    """``(run id, config, sweep value, seed)`` for every run of a config."""
    variants = [(None, cfg)] if cfg.sweep is None else [(v, cfg.with_sweep_value(v)) for v in cfg.sweep.values]
    plan = []
    for value, c in variants:
        for seed in cfg.seeds:
            rid = f"seed-{seed}" if value is None else f"{cfg.sweep.key}={value}-seed-{seed}"  # type: ignore[union-attr]
            plan.append((rid, c, value, seed))
    return plan


def run_task(cfg: ExperimentConfig, seed: int, sweep: dict[str, Any] | None, show_progress: bool) -> dict[str, Any]:
    """One planned run as an executor task (module level, so workers can import it)."""
    entry = run_one(cfg, seed, show_progress=show_progress)
    if sweep is not None:
        entry["sweep"] = sweep
    return entry


def _saved_run(path: Path, digest: str) -> dict[str, Any] | None:
    """The run stored at ``path`` if it was written for this config hash."""
    if path.is_file():
        try:
            saved = json.loads(path.read_text())
            if saved.get("config_hash") == digest:
                return saved["run"]
        except (json.JSONDecodeError, KeyError):
            pass  # rewritten when the run is redone
    return None


def run_experiment(cfg: ExperimentConfig, out_dir: str | Path, *, show_progress: bool | None = None,
                   executor: Executor | None = None) -> Path:
    """Run every (sweep value, seed) of ``cfg`` and write ``out_dir/results.json``.

    Each run is one task of ``executor`` (default: serial, in this process).
    Finished runs are saved as they end; runs already saved are skipped.

    Returns:
        The path of ``results.json``.

    Raises:
        TaskFailures: some runs failed (each with its run id and error); the
            others are saved and ``results.json`` is not written, so a rerun
            redoes only the failed runs.
    """
    out = Path(out_dir)
    progress = cfg.show_progress if show_progress is None else show_progress
    executor = executor or SerialExecutor()
    digest = config_hash(cfg)
    runs_dir = out / "runs"
    done: dict[str, dict[str, Any]] = {}
    tasks = []
    plan = _plan(cfg)
    for rid, c, value, seed in plan:
        saved = _saved_run(runs_dir / f"{rid}.json", digest)
        if saved is not None:
            done[rid] = saved
            continue
        sweep = None if value is None else {"key": cfg.sweep.key, "value": value}  # type: ignore[union-attr]
        # one bar over all runs: a run's own bars only when runs go one by one here
        tasks.append(Task(rid, run_task, (c, seed, sweep, progress and isinstance(executor, SerialExecutor))))

    def save(outcome: TaskOutcome) -> None:
        if outcome.ok:
            io.atomic_write_text(runs_dir / f"{outcome.task_id}.json",
                                 json.dumps({"config_hash": digest, "run": outcome.value}))
            done[outcome.task_id] = outcome.value

    raise_failures(executor.run(tasks, on_done=save, show_progress=progress, desc=cfg.name, unit="run"))
    entries = [done[rid] for rid, *_ in plan]
    first = entries[0]
    results = {
        "format_version": RESULTS_FORMAT_VERSION,
        "config": cfg.model_dump(mode="json"),
        "config_hash": digest,
        "versions": package_versions(),
        "env": {"state_coords": first["state_coords"], "size": cfg.env.size},
        "runs": entries,
    }
    target = out / "results.json"
    io.atomic_write_text(target, json.dumps(results, indent=1))
    return target


def load_results(path: str | Path) -> dict[str, Any]:
    """Read a ``results.json`` (or the folder holding one), checking its format."""
    return io.load_versioned_json(path, filename="results.json", kind="results", version=RESULTS_FORMAT_VERSION,
                                  hint="run `kdbirl run` first")


HOST_FIELDS = ("versions",)
"""Top-level ``results.json`` fields that describe the machine, not the experiment."""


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
