"""Every method side by side, for every experiment.

- ``compare_<name>.png``: the true reward and expert occupancy, then each method's
  posterior mean (top row) and std (bottom row), every method's maps on one colour scale
  per row, so that the methods can be compared by eye (first seed, first sweep value);
- ``bars_<name>.png``: per metric (EVD, nEVD, 0-1 action loss, where the results have
  them) and total wall time, a bar per method at the median over seeds, whiskers over
  the interquartile range and a dot per seed (first sweep value).
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from matplotlib.colors import Normalize

from kdbirl.envs.plotting import state_plotter
from kdbirl.report.figures import plt, shared_norm
from kdbirl.report.numbers import median_iqr
from kdbirl.report.registry import ExperimentSection, ReportContext, register_section
from kdbirl.report.results import Experiment, occupancy, per_method
from kdbirl.report.reward_maps import figure_lines
from kdbirl.report.tables import metric_label

MAPS_CAPTION = "Method comparison: posterior mean and std of every method (one colour scale per row)"
BARS_CAPTION = ("Method comparison: metrics and total time (bars: median over seeds, "
                "whiskers: interquartile range, dots: seeds)")
BAR_METRICS = ("evd", "nevd", "action_loss")
"""Metrics drawn as bars, in this order, where any method of the experiment reports them."""


def comparison_maps(exp: Experiment) -> plt.Figure:
    """Posterior mean and std of every method of ``exp`` on shared colour scales (one per row)."""
    run = exp.first_run
    plotter = state_plotter(run)
    keys = [k for k in exp.methods if k in run["methods"]]
    means = [run["methods"][k]["posterior_mean_reward"] for k in keys]
    stds = [run["methods"][k]["posterior_std_reward"] for k in keys]
    mean_norm, std_norm = shared_norm(means), shared_norm(stds, vmin=0.0)
    fig, axes = plt.subplots(2, 1 + len(keys), figsize=(3.0 * (1 + len(keys)) + 0.6, 6.0), layout="constrained",
                             squeeze=False)
    plotter.draw(axes[0][0], run["true_reward"], title=f"true reward\n{exp.reward_summary()}")
    plotter.draw(axes[1][0], occupancy(run), title=f"expert state occupancy\n(n = {len(run['expert_pairs'])} pairs)",
                 cmap="Greys", norm=Normalize(vmin=0))
    images = [None, None]
    for i, (key, mean, std) in enumerate(zip(keys, means, stds), start=1):
        images[0] = plotter.draw(axes[0][i], mean, title=f"{key}\nposterior mean", norm=mean_norm, colorbar=False)
        images[1] = plotter.draw(axes[1][i], std, title=f"{key}\nposterior std", cmap="magma", norm=std_norm,
                                 colorbar=False)
    for row, (img, label) in enumerate(zip(images, ("posterior mean (all methods)", "posterior std (all methods)"))):
        if img is not None:
            fig.colorbar(img, ax=list(axes[row][1:]), fraction=0.046 / max(1, len(keys)) * 2, pad=0.02, label=label)
    fig.suptitle(f"{exp.name}: every method's posterior ({exp.subtitle()})", fontsize=10)
    return fig


def _bar_panels(exp: Experiment) -> list[tuple[str, Callable[[dict[str, Any]], Any], bool]]:
    """``(label, getter, log scale)`` per panel: the metrics present, then total time."""
    runs = exp.first_runs
    present = {m for r in runs for rec in r["methods"].values() for m in rec["metrics"]}
    panels = [(metric_label(m), (lambda rec, m=m: rec["metrics"].get(m)), False) for m in BAR_METRICS if m in present]
    return panels + [("total wall time (s, log scale)", lambda rec: rec["runtime_s"]["total"], True)]


def bar_panel(ax: plt.Axes, methods: Sequence[str], per_method_values: Sequence[Sequence[Any]], *,
              log: bool = False) -> None:
    """Bars at the medians, IQR whiskers and per-seed dots: one bar per method.

    Args:
        methods: ``[M]`` bar labels.
        per_method_values: ``[M][seeds]`` values (``None`` or non-finite ones left out).
    """
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, values in enumerate(per_method_values):
        s = median_iqr(values)
        color = colors[i % len(colors)]
        if not s.points:
            continue
        ax.bar(i, s.median, width=0.6, color=color, alpha=0.55)
        ax.errorbar([i], [s.median], yerr=[[s.median - s.q1], [s.q3 - s.median]], color="black", capsize=4,
                    lw=1, ls="none")
        offsets = np.linspace(-0.18, 0.18, len(s.points)) if len(s.points) > 1 else np.zeros(1)
        ax.scatter(i + offsets, s.points, s=14, color="black", zorder=3, linewidths=0)
    ax.set_xticks(range(len(methods)), list(methods), rotation=20, ha="right", fontsize=8)
    if log:
        ax.set_yscale("log")
    ax.grid(axis="y", alpha=0.3)


def comparison_bars(exp: Experiment) -> plt.Figure:
    """Metric and time bars of every method of ``exp`` over the seeds of its first sweep value."""
    runs = exp.first_runs
    panels = _bar_panels(exp)
    fig, axes = plt.subplots(1, len(panels), figsize=(max(2.8, 0.55 * len(exp.methods) + 1.4) * len(panels), 3.6),
                             layout="constrained", squeeze=False)
    for ax, (label, get, log) in zip(axes[0], panels):
        bar_panel(ax, exp.methods, [per_method(runs, k, get) for k in exp.methods], log=log)
        ax.set_title(label, fontsize=9)
    where = exp.group_title(exp.groups[0][0])
    n = len(runs)
    fig.suptitle(f"{exp.name}: methods over {n} seed{'s' * (n != 1)}" + (f" ({where})" if where else ""),
                 fontsize=10)
    return fig


@register_section
class MethodComparison(ExperimentSection):
    """Side-by-side posterior maps and metric/time bars of every method."""

    name = "comparison"
    order = 50

    def applies(self, exp: Experiment) -> bool:
        return bool(exp.methods)

    def render(self, exp: Experiment, ctx: ReportContext) -> list[str]:
        maps = ctx.image(comparison_maps(exp), f"compare_{exp.slug}.png", f"{MAPS_CAPTION} ({exp.name})")
        bars = ctx.image(comparison_bars(exp), f"bars_{exp.slug}.png", f"{BARS_CAPTION} ({exp.name})")
        return figure_lines(MAPS_CAPTION, maps) + figure_lines(BARS_CAPTION, bars)
