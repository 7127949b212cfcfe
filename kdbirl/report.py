"""The report: ``report.md`` and its figures from one or more ``results.json``.

:func:`write_report` reads nothing from disk; it takes the dicts
:func:`kdbirl.harness.load_results` returns (one per experiment) and writes

- ``out_dir/report.md``: a title, the experiments with their config summary
  and package versions, then a section per experiment: a computed headline
  (lowest mean EVD, fastest mean total time), the figures, and markdown
  tables of every metric and every timing as mean ± sample std over seeds
  (per sweep value when the experiment sweeps);
- ``out_dir/figures/*.png``, named after the experiment:

  - ``fig1_<name>.png`` (linear family): true reward, expert state occupancy,
    KD-BIRL posterior mean and std over the grid (the paper's Figure 1);
    ``fig1_<name>_<name>....png`` puts several linear experiments in one
    figure, a row each, as the paper does;
  - ``fig2_<name>.png``: the exact grid posterior over ``beta`` (Figure 2),
    when a method recorded one (``grid`` in its results);
  - ``fig3_<name>.png`` (nonparametric family): true reward and every
    method's posterior mean and std, KD-BIRL's scaled to ``[0, 1]``
    (Figure 3);
  - ``scaling_<name>.png`` (sweeps): total wall time (log scale), EVD and
    nEVD against the swept value, one line per method, error bars over seeds.

Maps are drawn with ``x`` across and ``y`` up (origin lower left); state
``s`` sits at the cell ``state_coords[s] = (x, y)``, i.e. ``s = x * size + y``.
Figures and the report are first shown for the first seed (and first sweep
value); tables use every seed. Every file is written atomically.
"""
from __future__ import annotations

import io as _bytes_io
import math
import re
import statistics
import string
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, never a window; must precede the pyplot import
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kdbirl.io import atomic_write_bytes, atomic_write_text  # noqa: E402

# ----------------------------------------------------------------- input checks

_REQUIRED: dict[str, tuple[str, ...]] = {
    "results": ("format_version", "config", "versions", "runs"),
    "config": ("name", "seeds", "env", "reward", "demos", "methods"),
    "config.env": ("size",),
    "config.reward": ("family",),
    "config.demos": ("expert_pairs", "training_pairs", "training_rewards"),
    "run": ("seed", "state_coords", "true_reward", "expert_pairs", "methods"),
    "method": ("metrics", "runtime_s", "posterior_mean_reward", "posterior_std_reward"),
    "metrics": ("evd",),
    "runtime_s": ("data", "fit", "sample", "total"),
    "grid": ("axes", "probs"),
}
_FORMAT_VERSION = 1


def _require(d: Any, where: str, kind: str) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{where}: got {type(d).__name__}, expected a mapping")
    for key in _REQUIRED[kind]:
        if key not in d:
            raise ValueError(f"{where}.{key}: missing, expected this key in every results.json")


def _validate(results: Sequence[dict[str, Any]]) -> None:
    """Check every results set before anything is written.

    Raises:
        ValueError: naming the first missing key or inconsistent value.
    """
    if isinstance(results, dict) or not isinstance(results, Sequence) or len(results) == 0:
        raise ValueError("results: got an empty or non-list value, expected a list of at least one "
                         "results dict (kdbirl.harness.load_results)")
    for i, res in enumerate(results):
        where = f"results[{i}]"
        _require(res, where, "results")
        if res["format_version"] != _FORMAT_VERSION:
            raise ValueError(f"{where}.format_version: got {res['format_version']!r}, expected {_FORMAT_VERSION}")
        cfg = res["config"]
        _require(cfg, f"{where}.config", "config")
        for part in ("env", "reward", "demos"):
            _require(cfg[part], f"{where}.config.{part}", f"config.{part}")
        if not isinstance(res["runs"], list) or not res["runs"]:
            raise ValueError(f"{where}.runs: got {res['runs']!r:.40}, expected a non-empty list of runs")
        for j, run in enumerate(res["runs"]):
            _validate_run(run, f"{where}.runs[{j}]", sweeps=cfg.get("sweep") is not None)


def _validate_run(run: dict[str, Any], where: str, *, sweeps: bool) -> None:
    _require(run, where, "run")
    if sweeps and "sweep" not in run:
        raise ValueError(f"{where}.sweep: missing, expected it in every run of a sweeping config")
    n_states = len(run["state_coords"])
    if len(run["true_reward"]) != n_states:
        raise ValueError(f"{where}.true_reward: got {len(run['true_reward'])} values, "
                         f"expected {n_states} (one per state)")
    if any(len(c) != 2 for c in run["state_coords"]):
        raise ValueError(f"{where}.state_coords: got {run['state_coords']!r:.60}, expected an [x, y] pair per state")
    bad = [p for p in run["expert_pairs"] if len(p) != 2 or not 0 <= int(p[0]) < n_states]
    if bad:
        raise ValueError(f"{where}.expert_pairs: got pair {bad[0]!r}, expected [s, a] with 0 <= s < {n_states}")
    if not run["methods"]:
        raise ValueError(f"{where}.methods: got an empty mapping, expected at least one method")
    for key, rec in run["methods"].items():
        mw = f"{where}.methods[{key!r}]"
        _require(rec, mw, "method")
        _require(rec["metrics"], f"{mw}.metrics", "metrics")
        _require(rec["runtime_s"], f"{mw}.runtime_s", "runtime_s")
        for field in ("posterior_mean_reward", "posterior_std_reward"):
            if len(rec[field]) != n_states:
                raise ValueError(f"{mw}.{field}: got {len(rec[field])} values, expected {n_states} (one per state)")
        if "grid" in rec:
            _require(rec["grid"], f"{mw}.grid", "grid")
            axes, probs = rec["grid"]["axes"], np.asarray(rec["grid"]["probs"], dtype=float)
            if len(axes) != 2 or probs.shape != (len(axes[0]), len(axes[1])):
                raise ValueError(f"{mw}.grid.probs: got shape {probs.shape}, expected "
                                 f"(len(axes[0]), len(axes[1])) for two axes")


# ------------------------------------------------------------------ numbers

def _fmt(x: float) -> str:
    """Three significant digits; ``0`` for (signed) zero."""
    if not math.isfinite(x):
        return str(x)
    return "0" if x == 0 else f"{x:.3g}"


def _finite(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def _mean(values: Sequence[float | None]) -> float:
    ok = _finite(values)
    return statistics.fmean(ok) if ok else math.nan


def _std(values: Sequence[float | None]) -> float:
    """Sample standard deviation (``ddof = 1``) of the finite values; 0 for one value."""
    ok = _finite(values)
    return statistics.stdev(ok) if len(ok) > 1 else 0.0


def mean_pm_std(values: Sequence[float | None]) -> str:
    """``"mean ± std"`` over seeds (sample std, 3 significant digits).

    One value gives just the mean; missing or non-finite values are left
    out and counted (``"2 ± 1.41 (2/3 finite)"``); none at all gives ``"—"``.
    """
    ok = _finite(values)
    if not ok:
        return "—"
    text = _fmt(ok[0]) if len(ok) == 1 else f"{_fmt(statistics.fmean(ok))} ± {_fmt(statistics.stdev(ok))}"
    return text if len(ok) == len(values) else f"{text} ({len(ok)}/{len(values)} finite)"


# ---------------------------------------------------------------- experiments

_METRIC_LABELS = {
    "evd": "EVD ↓", "evd_posterior": "posterior EVD ↓", "nevd": "nEVD ↓", "action_loss": "0-1 action loss ↓",
    "pearson": "Pearson r ↑", "epic": "EPIC distance ↓", "cosine": "cosine(β̂, β) ↑",
    "w1_reference": "W1 to reference ↓",
}
_SWEEP_LABELS = {"env.size": "grid size l", "demos.expert_pairs": "expert pairs n",
                 "demos.training_pairs": "training pairs m", "env.slip": "slip probability"}
_METRIC_ORDER = ("evd", "evd_posterior", "nevd", "action_loss", "pearson", "epic", "cosine", "coverage",
                 "w1_reference")
_TIMINGS = ("data", "fit", "sample", "total")


def _metric_label(key: str) -> str:
    m = re.fullmatch(r"coverage_(\d+)", key)
    if m:
        return f"{m.group(1)}% coverage (target {int(m.group(1)) / 100:g})"
    return _METRIC_LABELS.get(key, key)


def _value_text(v: Any) -> str:
    return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)


class _Experiment:
    """One results set, its runs grouped by sweep value (``None`` without a sweep)."""

    def __init__(self, results: dict[str, Any], slug: str) -> None:
        self.results, self.slug = results, slug
        self.config: dict[str, Any] = results["config"]
        self.sweep: dict[str, Any] | None = self.config.get("sweep")
        groups: dict[Any, list[dict[str, Any]]] = {}
        for run in results["runs"]:
            groups.setdefault(run["sweep"]["value"] if self.sweep else None, []).append(run)
        order = list(self.sweep["values"]) if self.sweep and "values" in self.sweep else []
        values = sorted(groups, key=lambda v: (order.index(v) if v in order else len(order), str(v)))
        self.groups = [(v, sorted(groups[v], key=lambda r: r["seed"])) for v in values]
        present = [k for run in results["runs"] for k in run["methods"]]
        self.methods = [k for k in self.config["methods"] if k in present]
        self.methods += [k for k in dict.fromkeys(present) if k not in self.methods]

    @property
    def name(self) -> str:
        return self.config["name"]

    @property
    def family(self) -> str:
        return self.config["reward"]["family"]

    @property
    def first_run(self) -> dict[str, Any]:
        return self.groups[0][1][0]

    def group_title(self, value: Any) -> str:
        return "" if value is None else f"{self.sweep['key']} = {_value_text(value)}"  # type: ignore[index]

    def reward_summary(self) -> str:
        reward = self.config["reward"]
        if reward.get("target") is not None:
            return f"{self.family}, target cell {tuple(reward['target'])}"
        if self.family == "linear" and reward.get("true") is not None:
            return f"linear, β = [{', '.join(_fmt(b) for b in reward['true'])}]"
        return self.family


def _slugs(results: Sequence[dict[str, Any]]) -> list[str]:
    """File-safe experiment names, made unique (``name``, ``name-2``, ...)."""
    out: list[str] = []
    for res in results:
        base = re.sub(r"[^A-Za-z0-9_.-]", "_", str(res["config"]["name"])) or "experiment"
        slug, k = base, 2
        while slug in out:
            slug, k = f"{base}-{k}", k + 1
        out.append(slug)
    return out


def _kdbirl_key(methods: dict[str, Any]) -> str | None:
    """The KD-BIRL result to show: MCMC first, then the plain ``kdbirl`` key, then any non-grid, then any."""
    keys = [k for k in methods if k.split("@", 1)[0] == "kdbirl"]
    if not keys:
        return None
    rank = [lambda k: methods[k].get("method") in ("kdbirl-nuts", "kdbirl-hmc"),
            lambda k: k == "kdbirl",
            lambda k: "grid" not in methods[k] and methods[k].get("method") != "kdbirl-grid"]
    for is_preferred in rank:
        hit = [k for k in keys if is_preferred(k)]
        if hit:
            return hit[0]
    return keys[0]


# ------------------------------------------------------------------- figures

def _save(fig: plt.Figure, path: Path) -> Path:
    buf = _bytes_io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=110)
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _grid_of(values: Sequence[float], coords: Sequence[Sequence[int]]) -> np.ndarray:
    """``[size_y, size_x]`` array with ``values[s]`` at ``[y, x]`` of ``coords[s] = (x, y)``."""
    xy = np.asarray(coords, dtype=int)
    out = np.full((xy[:, 1].max() + 1, xy[:, 0].max() + 1), np.nan)
    out[xy[:, 1], xy[:, 0]] = np.asarray(values, dtype=float)
    return out


def _occupancy(run: dict[str, Any]) -> np.ndarray:
    """Share of expert pairs in each state, ``[S]``."""
    counts = np.zeros(len(run["state_coords"]))
    for s, _ in run["expert_pairs"]:
        counts[int(s)] += 1
    return counts / max(1, counts.sum())


def _map(ax: plt.Axes, values: Sequence[float], coords: Sequence[Sequence[int]], title: str,
         cmap: str = "viridis", vmin: float | None = None, vmax: float | None = None) -> None:
    """A grid map: ``x`` across, ``y`` up, a colorbar, cell values written in for small grids."""
    grid = _grid_of(values, coords)
    ny, nx = grid.shape
    img = ax.imshow(grid, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.figure.colorbar(img, ax=ax, fraction=0.046, pad=0.04)
    ax.set_xticks(range(nx))
    ax.set_yticks(range(ny))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title, fontsize=9)
    if max(nx, ny) <= 6:
        for y in range(ny):
            for x in range(nx):
                v = grid[y, x]
                if math.isfinite(v):
                    r, g, b, _ = img.cmap(img.norm(v))
                    dark = 0.299 * r + 0.587 * g + 0.114 * b < 0.5  # perceived luminance of the cell
                    ax.text(x, y, f"{v:.2g}", ha="center", va="center", fontsize=7,
                            color="white" if dark else "black")


def _letter(i: int) -> str:
    """Panel label: ``a`` to ``z``, then numbers."""
    return string.ascii_lowercase[i] if i < 26 else str(i + 1)


def _figure1_row(axes: Sequence[plt.Axes], exp: _Experiment, letters: Sequence[str]) -> None:
    run = exp.first_run
    coords = run["state_coords"]
    key = _kdbirl_key(run["methods"]) or next(iter(run["methods"]))
    rec = run["methods"][key]
    n = len(run["expert_pairs"])
    _map(axes[0], run["true_reward"], coords, f"({letters[0]}) {exp.name}: true reward\n{exp.reward_summary()}")
    _map(axes[1], _occupancy(run), coords, f"({letters[1]}) expert state occupancy\n(n = {n} pairs)", cmap="Greys",
         vmin=0)
    _map(axes[2], rec["posterior_mean_reward"], coords, f"({letters[2]}) posterior mean reward\n{key}")
    _map(axes[3], rec["posterior_std_reward"], coords, f"({letters[3]}) posterior std of reward\n{key}",
         cmap="magma", vmin=0)


def _subtitle(exp: _Experiment) -> str:
    run = exp.first_run
    value = exp.group_title(exp.groups[0][0])
    return f"seed {run['seed']}" + (f", {value}" if value else "")


def _figure1(exps: Sequence[_Experiment], path: Path) -> Path:
    fig, axes = plt.subplots(len(exps), 4, figsize=(13, 3.3 * len(exps)), layout="constrained", squeeze=False)
    for i, exp in enumerate(exps):
        _figure1_row(axes[i], exp, [_letter(4 * i + j) for j in range(4)])
    fig.suptitle("KD-BIRL on linear rewards (" + "; ".join(f"{e.name}: {_subtitle(e)}" for e in exps) + ")",
                 fontsize=10)
    return _save(fig, path)


def _grid_keys(exp: _Experiment) -> list[str]:
    return [k for k in exp.methods if "grid" in exp.first_run["methods"].get(k, {})]


def _figure2_panel(ax: plt.Axes, exp: _Experiment, key: str, letter: str) -> None:
    run = exp.first_run
    rec = run["methods"][key]
    b1, b2 = (np.asarray(a, dtype=float) for a in rec["grid"]["axes"])
    probs = np.asarray(rec["grid"]["probs"], dtype=float)
    mesh = ax.pcolormesh(b1, b2, probs.T, shading="nearest", cmap="viridis")
    ax.figure.colorbar(mesh, ax=ax, fraction=0.046, pad=0.04, label="posterior probability")
    total = probs.sum()
    mean = rec.get("posterior_mean_params") or (
        [float((probs.sum(1) * b1).sum() / total), float((probs.sum(0) * b2).sum() / total)] if total > 0 else None)
    true = run.get("true_params")
    if true is not None and len(true) == 2 and any(true):
        # a cosine reward distance identifies beta up to positive scale: show the whole ray
        reach = 2 * max(abs(b1).max(), abs(b2).max()) / max(abs(t) for t in true)
        ax.plot([0, true[0] * reach], [0, true[1] * reach], ls="--", lw=1, color="white", alpha=0.7,
                label="direction of true β")
        ax.set_xlim(b1.min() - _half_step(b1), b1.max() + _half_step(b1))
        ax.set_ylim(b2.min() - _half_step(b2), b2.max() + _half_step(b2))
    if true is not None and len(true) == 2:
        ax.plot(*true, marker="*", ms=16, mec="black", mfc="red", ls="none", clip_on=False, zorder=5,
                label=f"true β {_pair(true)}")
    if mean is not None and len(mean) == 2:
        ax.plot(*mean, marker="X", ms=11, mec="black", mfc="white", ls="none", clip_on=False, zorder=5,
                label=f"posterior mean {_pair(mean)}")
    ax.set_xlabel("β₁")
    ax.set_ylabel("β₂")
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=7, framealpha=0.85)
    ax.set_title(f"({letter}) {exp.name}: {key} posterior on the β grid\n{_subtitle(exp)}", fontsize=9)


def _half_step(axis: np.ndarray) -> float:
    return float(abs(axis[1] - axis[0])) / 2 if len(axis) > 1 else 0.5


def _pair(v: Sequence[float]) -> str:
    return f"[{', '.join(f'{x:.2f}' for x in v)}]"


def _figure2(panels: Sequence[tuple[_Experiment, str]], path: Path) -> Path:
    fig, axes = plt.subplots(1, len(panels), figsize=(4.8 * len(panels), 4.3), layout="constrained", squeeze=False)
    for i, (exp, key) in enumerate(panels):
        _figure2_panel(axes[0][i], exp, key, _letter(i))
    return _save(fig, path)


def _figure3_keys(exp: _Experiment) -> list[str]:
    """One result per method name, KD-BIRL's preferred one first."""
    methods = exp.first_run["methods"]
    first = _kdbirl_key(methods)
    keys = [first] if first else []
    seen = {"kdbirl"} if first else set()
    for k in exp.methods:
        name = k.split("@", 1)[0]
        if k in methods and name not in seen:
            keys.append(k)
            seen.add(name)
    return keys


def _figure3(exp: _Experiment, path: Path) -> Path:
    run = exp.first_run
    coords = run["state_coords"]
    keys = _figure3_keys(exp)
    fig, axes = plt.subplots(2, 1 + len(keys), figsize=(3.3 * (1 + len(keys)), 6.2), layout="constrained",
                             squeeze=False)
    _map(axes[0][0], run["true_reward"], coords, f"(a) true reward\n{exp.reward_summary()}")
    _map(axes[1][0], _occupancy(run), coords, f"expert state occupancy\n(n = {len(run['expert_pairs'])} pairs)",
         cmap="Greys", vmin=0)
    for i, key in enumerate(keys, start=1):
        rec = run["methods"][key]
        mean = np.asarray(rec["posterior_mean_reward"], dtype=float)
        std = np.asarray(rec["posterior_std_reward"], dtype=float)
        letter = _letter(i)
        if key.split("@", 1)[0] == "kdbirl":
            span = float(mean.max() - mean.min())
            mean = (mean - mean.min()) / span if span > 0 else np.zeros_like(mean)
            std = std / span if span > 0 else std
            _map(axes[0][i], mean, coords, f"({letter}) {key} posterior mean\nscaled to [0, 1]", vmin=0, vmax=1)
            _map(axes[1][i], std, coords, f"{key} posterior std\n(same scaling)", cmap="magma", vmin=0)
        else:
            _map(axes[0][i], mean, coords, f"({letter}) {key} posterior mean")
            _map(axes[1][i], std, coords, f"{key} posterior std", cmap="magma", vmin=0)
    fig.suptitle(f"{exp.name}: nonparametric reward ({_subtitle(exp)})", fontsize=10)
    return _save(fig, path)


def _scaling(exp: _Experiment, path: Path) -> Path:
    key = exp.sweep["key"]  # type: ignore[index]
    xs = [v for v, _ in exp.groups]
    panels = [("total wall time (s, log scale)", lambda rec: rec["runtime_s"]["total"]),
              ("EVD", lambda rec: rec["metrics"].get("evd")),
              ("nEVD", lambda rec: rec["metrics"].get("nevd"))]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.4 * len(panels), 3.8), layout="constrained")
    numeric = all(isinstance(x, (int, float)) for x in xs)
    for ax, (label, get) in zip(axes, panels):
        for method in exp.methods:
            per_value = [[get(r["methods"][method]) for r in runs if method in r["methods"]] for _, runs in exp.groups]
            means = np.array([_mean(v) for v in per_value])
            stds = np.array([_std(v) for v in per_value])
            pos = xs if numeric else list(range(len(xs)))
            ax.errorbar(pos, means, yerr=stds, marker="o", capsize=3, label=method)
        if label.startswith("total"):
            ax.set_yscale("log")
        if numeric and min(xs) > 0 and max(xs) / min(xs) >= 10:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks(range(len(xs)), [_value_text(x) for x in xs])
        elif all(float(x).is_integer() for x in xs):
            ax.set_xticks(xs, [_value_text(x) for x in xs])
        ax.set_xlabel(_SWEEP_LABELS.get(key, key))
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    n_seeds = len(exp.config["seeds"])
    fig.suptitle(f"{exp.name}: scaling with {_SWEEP_LABELS.get(key, key)} "
                 f"(mean ± std over {n_seeds} seed{'s' * (n_seeds != 1)})", fontsize=10)
    return _save(fig, path)


# -------------------------------------------------------------------- tables

def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _metric_keys(runs: Sequence[dict[str, Any]]) -> list[str]:
    """Every metric key of the runs: the known ones in a fixed order, then the rest alphabetically."""
    def rank(key: str) -> tuple[int, str]:
        base = "coverage" if re.fullmatch(r"coverage_\d+", key) else key
        return (_METRIC_ORDER.index(base) if base in _METRIC_ORDER else len(_METRIC_ORDER), key)

    return sorted({m for r in runs for rec in r["methods"].values() for m in rec["metrics"]}, key=rank)


def _per_method(runs: Sequence[dict[str, Any]], method: str, get) -> list[float | None]:
    return [get(r["methods"][method]) for r in runs if method in r["methods"]]


def metrics_table(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """Markdown table: a row per metric, a column per method, ``mean ± std`` over the runs (seeds)."""
    rows = [[_metric_label(m)] + [mean_pm_std(_per_method(runs, k, lambda rec, m=m: rec["metrics"].get(m)))
                                  if any(m in r["methods"].get(k, {}).get("metrics", {}) for r in runs) else "—"
                                  for k in methods]
            for m in _metric_keys(runs)]
    return _table(["metric"] + [f"`{k}`" for k in methods], rows)


def timings_table(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """Markdown table: a row per phase (data, fit, sample, total), seconds as ``mean ± std``."""
    rows = [[f"{phase} (s)"] + [mean_pm_std(_per_method(runs, k, lambda rec, p=phase: rec["runtime_s"][p]))
                                for k in methods] for phase in _TIMINGS]
    return _table(["phase"] + [f"`{k}`" for k in methods], rows)


def _reference_key(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str | None:
    """The method the others' ``w1_reference`` is measured against: the one result without it."""
    has = {k: any("w1_reference" in r["methods"].get(k, {}).get("metrics", {}) for r in runs) for k in methods}
    without = [k for k in methods if not has[k]]
    return without[0] if any(has.values()) and len(without) == 1 else None


def _lowest(scores: dict[str, float]) -> tuple[list[str], float]:
    """The methods tied at the lowest finite score (relative tolerance 1e-9) and that score."""
    finite = {k: v for k, v in scores.items() if math.isfinite(v)}
    if not finite:
        return [], math.nan
    best = min(finite.values())
    tol = 1e-12 + 1e-9 * abs(best)
    return [k for k, v in finite.items() if abs(v - best) <= tol], best


def _names(keys: Sequence[str]) -> str:
    quoted = [f"`{k}`" for k in keys]
    return quoted[0] if len(quoted) == 1 else "a tie between " + ", ".join(quoted[:-1]) + " and " + quoted[-1]


def headline(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """One sentence: the method with the lowest mean EVD and the one with the fastest mean total time."""
    evd = {k: _mean(_per_method(runs, k, lambda rec: rec["metrics"].get("evd"))) for k in methods}
    total = {k: _mean(_per_method(runs, k, lambda rec: rec["runtime_s"]["total"])) for k in methods}
    n = len({r["seed"] for r in runs})
    parts = []
    winners, best = _lowest(evd)
    if winners:
        rest = sorted((v, k) for k, v in evd.items() if k not in winners and math.isfinite(v))
        nxt = f"; next `{rest[0][1]}` at {_fmt(rest[0][0])}" if rest else ""
        parts.append(f"lowest mean EVD: {_names(winners)} ({_fmt(best)}{nxt})")
    else:
        parts.append("lowest mean EVD: none (no finite EVD)")
    winners, best = _lowest(total)
    if winners:
        slowest = max((v, k) for k, v in total.items() if math.isfinite(v))
        slow = f"; slowest `{slowest[1]}` at {_fmt(slowest[0])} s" if slowest[1] not in winners else ""
        parts.append(f"fastest mean total time: {_names(winners)} ({_fmt(best)} s{slow})")
    return f"**Headline** (mean over {n} seed{'s' * (n != 1)}): " + "; ".join(parts) + "."


# -------------------------------------------------------------------- report

def _summary_table(exps: Sequence[_Experiment]) -> str:
    rows = []
    for e in exps:
        c = e.config
        values = ", ".join(_value_text(v) for v in e.sweep.get("values", [])) if e.sweep else ""
        cells = {key: f"{values} (swept)" if e.sweep and e.sweep["key"] == key
                 else _value_text(c[key.split(".")[0]][key.split(".")[1]])
                 for key in ("env.size", "demos.expert_pairs", "demos.training_pairs", "demos.training_rewards")}
        sweep = f"{e.sweep['key']} ∈ {{{values}}}" if e.sweep else "—"
        rows.append([f"`{e.slug}`", e.reward_summary(), *cells.values(), ", ".join(str(s) for s in c["seeds"]),
                     ", ".join(f"`{k}`" for k in c["methods"]), sweep])
    return _table(["experiment", "reward", "grid size l", "expert pairs n", "training pairs m",
                   "training rewards K", "seeds", "methods", "sweep"], rows)


def _versions_table(exps: Sequence[_Experiment]) -> str:
    packages = list(dict.fromkeys(p for e in exps for p in e.results["versions"]))
    rows = [[f"`{e.slug}`"] + [str(e.results["versions"].get(p, "—")) for p in packages] for e in exps]
    return _table(["experiment"] + packages, rows)


def _figure_md(path: Path, out: Path, caption: str) -> str:
    return f"![{caption}]({path.relative_to(out).as_posix()})"


def _experiment_section(exp: _Experiment, out: Path, figures: dict[str, Path]) -> list[str]:
    lines = [f"## Experiment `{exp.slug}`", "", f"Reward: {exp.reward_summary()}; methods: "
             + ", ".join(f"`{k}`" for k in exp.methods) + ".", ""]
    for value, runs in exp.groups:
        prefix = f"{exp.group_title(value)}: " if value is not None else ""
        lines += [f"- {prefix}{headline(runs, exp.methods)}" if exp.sweep else headline(runs, exp.methods)]
    lines.append("")
    captions = {"fig1": "Figure 1 style: true reward, expert occupancy, KD-BIRL posterior mean and std",
                "fig2": "Figure 2 style: posterior on the β grid (★ true β, ✕ posterior mean)",
                "fig3": "Figure 3 style: true reward and posterior means (KD-BIRL scaled to [0, 1]) and stds",
                "scaling": "Scaling with the swept value"}
    for kind, caption in captions.items():
        if kind in figures:
            lines += [f"### {caption}", "", _figure_md(figures[kind], out, f"{caption} ({exp.name})"), ""]
    for value, runs in exp.groups:
        n = len(runs)
        where = f" ({exp.group_title(value)})" if value is not None else ""
        lines += [f"### Metrics{where}", "",
                  f"Mean ± sample std over {n} seed{'s' * (n != 1)} "
                  f"({', '.join(str(r['seed']) for r in runs)}); ↓ lower is better, ↑ higher is better.", "",
                  metrics_table(runs, exp.methods), ""]
        ref = _reference_key(runs, exp.methods)
        if ref:
            lines += [f"W1 to reference: mean over states of the Wasserstein-1 distance between each state's "
                      f"reward marginal and that of `{ref}`.", ""]
        data_s = _finite([r.get("expert_data_s") for r in runs])
        lines += [f"### Timings{where}", "", "Wall time in seconds, mean ± sample std over seeds"
                  + (f"; expert demonstrations took {mean_pm_std(data_s)} s per seed, shared by all methods"
                     if data_s else "") + ".", "", timings_table(runs, exp.methods), ""]
    return lines


def _draw_figures(exps: Sequence[_Experiment], fig_dir: Path) -> tuple[list[dict[str, Path]], dict[str, Path]]:
    """Every figure: per experiment, and paper-style combined ones when several experiments are linear."""
    per: list[dict[str, Path]] = []
    for e in exps:
        figs: dict[str, Path] = {}
        if e.family == "linear":
            figs["fig1"] = _figure1([e], fig_dir / f"fig1_{e.slug}.png")
        if _grid_keys(e):
            figs["fig2"] = _figure2([(e, k) for k in _grid_keys(e)], fig_dir / f"fig2_{e.slug}.png")
        if e.family == "nonparametric":
            figs["fig3"] = _figure3(e, fig_dir / f"fig3_{e.slug}.png")
        if e.sweep and len(e.groups) > 1:
            figs["scaling"] = _scaling(e, fig_dir / f"scaling_{e.slug}.png")
        per.append(figs)
    combined: dict[str, Path] = {}
    linear = [e for e in exps if e.family == "linear"]
    if len(linear) > 1:
        combined["fig1"] = _figure1(linear, fig_dir / f"fig1_{_joined(linear)}.png")
    gridded = [(e, _grid_keys(e)[0]) for e in exps if _grid_keys(e)]
    if len(gridded) > 1:
        combined["fig2"] = _figure2(gridded, fig_dir / f"fig2_{_joined([e for e, _ in gridded])}.png")
    return per, combined


def _joined(exps: Sequence[_Experiment]) -> str:
    name = "_".join(e.slug for e in exps)
    return name if len(name) <= 120 else name[:100] + f"_and_{len(exps) - 1}_more"


def write_report(results: list[dict[str, Any]], out_dir: str | Path) -> Path:
    """Write ``out_dir/report.md`` and ``out_dir/figures/*.png`` for one or more experiments.

    Args:
        results: one ``results.json`` dict per experiment, as
            :func:`kdbirl.harness.load_results` returns them.
        out_dir: the report folder (created if needed).

    Returns:
        The path of ``report.md``.

    Raises:
        ValueError: ``results`` is empty, or a results dict lacks a required
            key (the message names it) or has inconsistent lengths. Nothing
            is written then.
    """
    _validate(results)
    out = Path(out_dir)
    exps = [_Experiment(r, s) for r, s in zip(results, _slugs(results))]
    per, combined = _draw_figures(exps, out / "figures")
    lines = ["# KD-BIRL experiment report", "",
             f"{len(exps)} experiment{'s' * (len(exps) != 1)}. Figures show the first seed"
             " (and first sweep value); tables and headlines use every seed. Comparisons are as measured.", "",
             "## Experiments", "", _summary_table(exps), "", "### Versions", "", _versions_table(exps), ""]
    if combined:
        lines += ["## All linear experiments", ""]
        names = {"fig1": "Figure 1 style", "fig2": "Figure 2 style"}
        lines += [_figure_md(p, out, f"{names[k]}, all linear experiments") + "\n" for k, p in combined.items()]
    for exp, figs in zip(exps, per):
        lines += _experiment_section(exp, out, figs)
    target = out / "report.md"
    atomic_write_text(target, "\n".join(lines).rstrip() + "\n")
    return target
