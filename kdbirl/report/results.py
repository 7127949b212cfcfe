"""The report's view of ``results.json``: checks before anything is written, and one experiment's runs.

:func:`validate_results` checks the keys every section relies on and raises one
``ValueError`` naming the first missing or inconsistent one. :class:`Experiment` groups a
results set's runs by sweep value and answers the questions sections ask of it (which
methods it has, which of them carry a given record such as ``grid``), so that a section
decides what it can render from what the results hold.
"""
from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from kdbirl.report.numbers import fmt, value_text

FORMAT_VERSION = 1
"""The ``results.json`` format version the report reads."""

_REQUIRED: dict[str, tuple[str, ...]] = {
    "results": ("format_version", "config", "versions", "runs"),
    "config": ("name", "seeds", "env", "reward", "demos", "methods"),
    "config.env": (),  # every environment has its own settings (Gridworld: size, slip)
    "config.reward": ("family",),
    "config.demos": ("expert_pairs", "training_pairs", "training_rewards"),
    "run": ("seed", "true_reward", "expert_pairs", "methods"),
    "method": ("metrics", "runtime_s", "posterior_mean_reward", "posterior_std_reward"),
    "metrics": ("evd",),
    "runtime_s": ("data", "fit", "sample", "total"),
    "grid": ("axes", "probs"),
}


def require(d: Any, where: str, keys: Sequence[str]) -> None:
    """Raise ``ValueError`` naming ``where.key`` for the first of ``keys`` missing from the mapping ``d``."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{where}: got {type(d).__name__}, expected a mapping")
    for key in keys:
        if key not in d:
            raise ValueError(f"{where}.{key}: missing, expected this key in every results.json")


def validate_results(results: Sequence[dict[str, Any]]) -> None:
    """Check every results set before anything is written.

    Raises:
        ValueError: naming the first missing key or inconsistent value.
    """
    if isinstance(results, dict) or not isinstance(results, Sequence) or len(results) == 0:
        raise ValueError("results: got an empty or non-list value, expected a list of at least one "
                         "results dict (kdbirl.harness.load_results)")
    for i, res in enumerate(results):
        where = f"results[{i}]"
        require(res, where, _REQUIRED["results"])
        if res["format_version"] != FORMAT_VERSION:
            raise ValueError(f"{where}.format_version: got {res['format_version']!r}, expected {FORMAT_VERSION}")
        cfg = res["config"]
        require(cfg, f"{where}.config", _REQUIRED["config"])
        for part in ("env", "reward", "demos"):
            if part == "env" and cfg["env"].get("name", "gridworld") != "gridworld":
                require(cfg["env"], f"{where}.config.env", ())  # other environments have no grid size
                continue
            require(cfg[part], f"{where}.config.{part}", _REQUIRED[f"config.{part}"])
        if not isinstance(res["runs"], list) or not res["runs"]:
            raise ValueError(f"{where}.runs: got {res['runs']!r:.40}, expected a non-empty list of runs")
        for j, run in enumerate(res["runs"]):
            _validate_run(run, f"{where}.runs[{j}]", sweeps=cfg.get("sweep") is not None)


def _validate_run(run: dict[str, Any], where: str, *, sweeps: bool) -> None:
    require(run, where, _REQUIRED["run"])
    if sweeps and "sweep" not in run:
        raise ValueError(f"{where}.sweep: missing, expected it in every run of a sweeping config")
    if run["true_reward"] is None:
        raise ValueError(f"{where}.true_reward: got None (a run without a true reward, kdbirl.behaviour), "
                         "expected a true reward; write its tables with scripts/env_report.py")
    n_states = len(run["true_reward"])
    coords = run.get("state_coords")
    if coords is not None:  # optional: a non-grid environment has none
        if len(coords) != n_states:
            raise ValueError(f"{where}.true_reward: got {n_states} values, expected {len(coords)} (one per state)")
        if any(len(c) != 2 for c in coords):
            raise ValueError(f"{where}.state_coords: got {coords!r:.60}, expected an [x, y] pair per state")
    bad = [p for p in run["expert_pairs"] if len(p) != 2 or not 0 <= int(p[0]) < n_states]
    if bad:
        raise ValueError(f"{where}.expert_pairs: got pair {bad[0]!r}, expected [s, a] with 0 <= s < {n_states}")
    if not run["methods"]:
        raise ValueError(f"{where}.methods: got an empty mapping, expected at least one method")
    for key, rec in run["methods"].items():
        mw = f"{where}.methods[{key!r}]"
        require(rec, mw, _REQUIRED["method"])
        require(rec["metrics"], f"{mw}.metrics", _REQUIRED["metrics"])
        require(rec["runtime_s"], f"{mw}.runtime_s", _REQUIRED["runtime_s"])
        for field in ("posterior_mean_reward", "posterior_std_reward"):
            if len(rec[field]) != n_states:
                raise ValueError(f"{mw}.{field}: got {len(rec[field])} values, expected {n_states} (one per state)")
        if "grid" in rec:
            require(rec["grid"], f"{mw}.grid", _REQUIRED["grid"])
            axes, probs = rec["grid"]["axes"], np.asarray(rec["grid"]["probs"], dtype=float)
            if len(axes) != 2 or probs.shape != (len(axes[0]), len(axes[1])):
                raise ValueError(f"{mw}.grid.probs: got shape {probs.shape}, expected "
                                 f"(len(axes[0]), len(axes[1])) for two axes")


class Experiment:
    """One results set, its runs grouped by sweep value (``None`` without a sweep).

    Args:
        results: a validated ``results.json`` dict.
        slug: its file-safe, unique name (:func:`slugs`).
    """

    def __init__(self, results: dict[str, Any], slug: str) -> None:
        self.results, self.slug = results, slug
        self.config: dict[str, Any] = results["config"]
        self.sweep: dict[str, Any] | None = self.config.get("sweep")
        groups: dict[Any, list[dict[str, Any]]] = {}
        for run in results["runs"]:
            groups.setdefault(run["sweep"]["value"] if self.sweep else None, []).append(run)
        order = list(self.sweep["values"]) if self.sweep and "values" in self.sweep else []
        values = sorted(groups, key=lambda v: (order.index(v) if v in order else len(order), str(v)))
        self.groups: list[tuple[Any, list[dict[str, Any]]]] = [
            (v, sorted(groups[v], key=lambda r: r["seed"])) for v in values]
        present = [k for run in results["runs"] for k in run["methods"]]
        self.methods: list[str] = [k for k in self.config["methods"] if k in present]
        self.methods += [k for k in dict.fromkeys(present) if k not in self.methods]

    @property
    def name(self) -> str:
        return self.config["name"]

    @property
    def family(self) -> str:
        """The reward family (``config.reward.family``)."""
        return self.config["reward"]["family"]

    @property
    def first_run(self) -> dict[str, Any]:
        """The run figures show: first sweep value, lowest seed."""
        return self.groups[0][1][0]

    @property
    def first_runs(self) -> list[dict[str, Any]]:
        """Every seed's run of the first sweep value."""
        return self.groups[0][1]

    def methods_with(self, record: str) -> list[str]:
        """The methods whose first-run result carries ``record`` (e.g. ``"grid"``), in report order."""
        methods = self.first_run["methods"]
        return [k for k in self.methods if record in methods.get(k, {})]

    def group_title(self, value: Any) -> str:
        """``"key = value"`` for a sweep value; empty without a sweep."""
        return "" if value is None else f"{self.sweep['key']} = {value_text(value)}"  # type: ignore[index]

    def subtitle(self) -> str:
        """Which run the figures show: ``"seed 0"`` or ``"seed 0, env.size = 3"``."""
        value = self.group_title(self.groups[0][0])
        return f"seed {self.first_run['seed']}" + (f", {value}" if value else "")

    def reward_summary(self) -> str:
        reward = self.config["reward"]
        if reward.get("target") is not None:
            return f"{self.family}, target cell {tuple(reward['target'])}"
        if reward.get("true") == "sample":  # a truth per seed (each run's true_params)
            return f"{self.family}, truth drawn from the prior per seed"
        if self.family == "linear" and reward.get("true") is not None:
            return f"linear, β = [{', '.join(fmt(b) for b in reward['true'])}]"
        return self.family


def slugs(results: Sequence[dict[str, Any]]) -> list[str]:
    """File-safe experiment names, made unique (``name``, ``name-2``, ...)."""
    out: list[str] = []
    for res in results:
        base = re.sub(r"[^A-Za-z0-9_.-]", "_", str(res["config"]["name"])) or "experiment"
        slug, k = base, 2
        while slug in out:
            slug, k = f"{base}-{k}", k + 1
        out.append(slug)
    return out


def joined_slug(exps: Sequence[Experiment]) -> str:
    """One file-name part for several experiments (shortened past 120 characters)."""
    name = "_".join(e.slug for e in exps)
    return name if len(name) <= 120 else name[:100] + f"_and_{len(exps) - 1}_more"


def per_method(runs: Sequence[dict[str, Any]], method: str, get) -> list[float | None]:
    """``get(record)`` for ``method``'s record in each run that has it."""
    return [get(r["methods"][method]) for r in runs if method in r["methods"]]


def occupancy(run: Mapping[str, Any]) -> np.ndarray:
    """Share of the run's expert pairs in each state, ``[S]``."""
    counts = np.zeros(len(run["true_reward"]))
    for s, _ in run["expert_pairs"]:
        counts[int(s)] += 1
    return counts / max(1, counts.sum())
