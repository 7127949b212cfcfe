"""Scaling with a swept setting: wall time, EVD and nEVD against the swept value, per method.

``scaling_<name>.png`` for an experiment that sweeps over more than one value. Each
method's line joins the medians over seeds; the error bars span the interquartile range
and the dots are the seeds themselves (:func:`kdbirl.report.numbers.median_iqr`), so no
bar runs below the smallest value measured (EVD and times cannot be negative).
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from kdbirl.report.figures import plt
from kdbirl.report.numbers import median_iqr, value_text
from kdbirl.report.registry import ExperimentSection, ReportContext, register_section
from kdbirl.report.results import Experiment
from kdbirl.report.reward_maps import figure_lines

CAPTION = "Scaling with the swept value"
SWEEP_LABELS = {"env.size": "grid size l", "demos.expert_pairs": "expert pairs n",
                "demos.training_pairs": "training pairs m", "env.slip": "slip probability"}
PANELS: tuple[tuple[str, Callable[[dict[str, Any]], Any]], ...] = (
    ("total wall time (s, log scale)", lambda rec: rec["runtime_s"]["total"]),
    ("EVD", lambda rec: rec["metrics"].get("evd")),
    ("nEVD", lambda rec: rec["metrics"].get("nevd")),
)


def dodge(positions: Sequence[float], index: int, count: int, *, log: bool, spacing: float) -> np.ndarray:
    """Positions shifted a little per method so that methods' seeds do not hide each other."""
    offset = (index - (count - 1) / 2) * 0.06
    pos = np.asarray(positions, dtype=float)
    return pos * (1.0 + offset) if log else pos + offset * spacing


def median_iqr_panel(ax: plt.Axes, positions: Sequence[float], per_value: Sequence[Sequence[Any]], *,
                     label: str, color: Any, log_x: bool, index: int = 0, count: int = 1) -> None:
    """One method's medians joined by a line, IQR error bars and per-seed dots, on ``ax``.

    Args:
        positions: ``[V]`` x positions of the swept values.
        per_value: ``[V][seeds]`` the measured values (``None`` or non-finite ones left out).
    """
    spacing = float(np.min(np.diff(sorted(positions)))) if len(positions) > 1 else 1.0
    x = dodge(positions, index, count, log=log_x, spacing=spacing)
    spreads = [median_iqr(v) for v in per_value]
    med = np.array([s.median for s in spreads])
    err = np.array([[s.median - s.q1 for s in spreads], [s.q3 - s.median for s in spreads]])
    ax.errorbar(x, med, yerr=err, marker="o", capsize=3, label=label, color=color)
    for xi, s in zip(x, spreads):
        ax.scatter(np.full(len(s.points), xi), s.points, s=14, color=color, alpha=0.6, zorder=3, linewidths=0)


def scaling_figure(exp: Experiment) -> plt.Figure:
    """The three scaling panels of a sweeping experiment."""
    key = exp.sweep["key"]  # type: ignore[index]
    xs = [v for v, _ in exp.groups]
    numeric = all(isinstance(x, (int, float)) for x in xs)
    log_x = numeric and min(xs) > 0 and max(xs) / min(xs) >= 10
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.4 * len(PANELS), 3.8), layout="constrained")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (label, get) in zip(axes, PANELS):
        for i, method in enumerate(exp.methods):
            per_value = [[get(r["methods"][method]) for r in runs if method in r["methods"]] for _, runs in exp.groups]
            median_iqr_panel(ax, xs if numeric else list(range(len(xs))), per_value, label=method,
                             color=colors[i % len(colors)], log_x=log_x, index=i, count=len(exp.methods))
        if label.startswith("total"):
            ax.set_yscale("log")
        if log_x:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks(range(len(xs)), [value_text(x) for x in xs])
        elif all(float(x).is_integer() for x in xs):
            ax.set_xticks(xs, [value_text(x) for x in xs])
        ax.set_xlabel(SWEEP_LABELS.get(key, key))
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    n_seeds = len(exp.config["seeds"])
    fig.suptitle(f"{exp.name}: scaling with {SWEEP_LABELS.get(key, key)} (median and interquartile range "
                 f"over {n_seeds} seed{'s' * (n_seeds != 1)}; dots: seeds)", fontsize=10)
    return fig


@register_section
class Scaling(ExperimentSection):
    """The scaling figure of an experiment that sweeps over more than one value."""

    name = "scaling"
    order = 40

    def applies(self, exp: Experiment) -> bool:
        return exp.sweep is not None and len(exp.groups) > 1

    def render(self, exp: Experiment, ctx: ReportContext) -> list[str]:
        image = ctx.image(scaling_figure(exp), f"scaling_{exp.slug}.png", f"{CAPTION} ({exp.name})")
        return figure_lines(CAPTION, image)
