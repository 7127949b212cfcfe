"""The crossover study's figure, table and computed statement (issue "KD-BIRL at scale").

Input: the ``results.json`` of a config that sweeps ``env.size``
(``configs/scale-features.yaml``). For every method and state count ``S``
the runs' wall time split (training data, fit, inference, metrics; the
harness's ``runtime_s``) and accuracy (nEVD) are averaged over seeds. Each
method is charged what it would cost alone: where a KD-BIRL variant reused
another's training set or calibration (``kdbirl@paper`` after ``kdbirl``,
:mod:`kdbirl.reuse`), their recorded build time is added back
(:func:`kdbirl.harness.standalone_seconds`);
:func:`crossover_statement` then says from which ``S`` on KD-BIRL's total
wall time is below BIRL's at equal or better accuracy, and where it is not.

The report section :class:`Crossover` (order 45, after the scaling figure)
renders them for every experiment that sweeps ``env.size`` over two or more
values with both KD-BIRL and BIRL.
"""
from __future__ import annotations

import statistics
from dataclasses import dataclass
from typing import Any

import matplotlib.pyplot as plt

from kdbirl.harness import standalone_seconds
from kdbirl.report.registry import ExperimentSection, ReportContext, register_section
from kdbirl.report.results import Experiment
from kdbirl.report.tables import md_table

PHASES = ("data", "fit", "sample", "metrics")
"""The wall-time split, in the harness's ``runtime_s`` names (``sample`` is inference)."""
PHASE_NAMES = {"data": "training data", "fit": "fit", "sample": "inference", "metrics": "metrics"}
ACCURACY_SLACK = 0.05
"""KD-BIRL counts as equally accurate when its mean nEVD is at most BIRL's plus this."""


@dataclass(frozen=True)
class CrossoverPoint:
    """One method at one grid size, averaged over seeds."""

    method: str
    """The methods key (``kdbirl``, ``birl``, ``avril``, ``kdbirl@grid``, ...)."""
    n_states: int
    """``S = l^2``."""
    seeds: int
    """Runs averaged."""
    seconds: dict[str, float]
    """Mean seconds per phase (:data:`PHASES`) and ``total`` (the method's wall time plus its metrics)."""
    nevd: float
    """Mean nEVD of the posterior-mean reward."""
    nevd_std: float
    """Sample standard deviation of the nEVD over seeds (0 for one seed)."""


def crossover_points(results: dict[str, Any]) -> list[CrossoverPoint]:
    """Per (method, S) means over seeds of a ``results.json`` that sweeps ``env.size``.

    Raises:
        ValueError: the results do not sweep ``env.size``.
    """
    sweep = results.get("config", {}).get("sweep") or {}
    if sweep.get("key") != "env.size":
        raise ValueError(f"results: sweep key {sweep.get('key')!r}, expected 'env.size' for the crossover study")
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for run in results["runs"]:
        size = int(run["sweep"]["value"])
        for key, rec in run["methods"].items():
            groups.setdefault((key, size * size), []).append(rec)
    points = []
    for (key, S), recs in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        seconds = {p: statistics.fmean(standalone_seconds(r["runtime_s"], p) for r in recs) for p in PHASES}
        seconds["total"] = statistics.fmean(standalone_seconds(r["runtime_s"], "total")
                                            + r["runtime_s"].get("metrics", 0.0) for r in recs)
        nevd = [r["metrics"]["nevd"] for r in recs]
        points.append(CrossoverPoint(key, S, len(recs), seconds, statistics.fmean(nevd),
                                     statistics.stdev(nevd) if len(nevd) > 1 else 0.0))
    return points


def crossover_statement(points: list[CrossoverPoint], kdbirl: str = "kdbirl", birl: str = "birl") -> str:
    """Where KD-BIRL is cheaper than BIRL at equal or better accuracy, computed from the points.

    "Equal or better" means KD-BIRL's mean nEVD is at most BIRL's plus
    :data:`ACCURACY_SLACK`. The statement names the smallest ``S`` from which
    that holds at every larger measured ``S``, and the sizes where it fails
    and why (slower, or less accurate).
    """
    by = {(p.method, p.n_states): p for p in points}
    sizes = sorted({p.n_states for p in points if (kdbirl, p.n_states) in by and (birl, p.n_states) in by})
    if not sizes:
        return f"No size has both `{kdbirl}` and `{birl}` runs; no crossover can be stated."
    wins, reasons = [], {}
    for S in sizes:
        k, b = by[(kdbirl, S)], by[(birl, S)]
        cheaper = k.seconds["total"] < b.seconds["total"]
        accurate = k.nevd <= b.nevd + ACCURACY_SLACK
        wins.append(cheaper and accurate)
        if not wins[-1]:
            why = []
            if not cheaper:
                why.append(f"slower ({k.seconds['total']:.1f} s vs {b.seconds['total']:.1f} s)")
            if not accurate:
                why.append(f"less accurate (nEVD {k.nevd:.3f} vs {b.nevd:.3f})")
            reasons[S] = " and ".join(why)
    ratio = {S: by[(kdbirl, S)].seconds["total"] / by[(birl, S)].seconds["total"] for S in sizes}
    ratios = ", ".join(f"S = {S}: {ratio[S]:.2f}" for S in sizes)
    first = next((S for i, S in enumerate(sizes) if all(wins[i:])), None)
    if first is None:
        text = f"KD-BIRL is not cheaper than BIRL at equal accuracy at the largest measured size (S = {sizes[-1]})."
    elif first == sizes[0]:
        text = f"KD-BIRL is cheaper than BIRL at equal or better accuracy at every measured size (from S = {first})."
    else:
        text = f"From S = {first} on, KD-BIRL is cheaper than BIRL at equal or better accuracy."
    earlier = [S for i, S in enumerate(sizes) if wins[i] and (first is None or S < first)]
    also = f" It also is at S = {', '.join(map(str, earlier))}." if earlier else ""
    fails = "; ".join(f"at S = {S} it is {why}" for S, why in reasons.items())
    tail = also + (f" Where it is not: {fails}." if fails else "")
    return (f"{text}{tail} KD-BIRL / BIRL total wall time: {ratios} (equal accuracy: KD-BIRL's mean nEVD at most "
            f"BIRL's + {ACCURACY_SLACK}).")


def crossover_table(points: list[CrossoverPoint]) -> str:
    """Markdown: one row per (S, method) with the mean time split and nEVD."""
    head = ["S", "method", *(f"{PHASE_NAMES[p]} (s)" for p in PHASES), "total (s)", "nEVD", "seeds"]
    rows = [[str(p.n_states), f"`{p.method}`", *(f"{p.seconds[k]:.2f}" for k in PHASES),
             f"{p.seconds['total']:.2f}", f"{p.nevd:.3f} ± {p.nevd_std:.3f}", str(p.seeds)] for p in points]
    return md_table(head, rows)


def crossover_figure(points: list[CrossoverPoint], title: str = "") -> plt.Figure:
    """Three panels against S (log axes): total wall time labelled with the mean nEVD
    reached, each method's time split, and nEVD (linear axis)."""
    methods = sorted({p.method for p in points})
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    styles = {"data": ":", "fit": "-.", "sample": "-", "metrics": "--"}
    for i, m in enumerate(methods):
        pts = [p for p in points if p.method == m]
        S = [p.n_states for p in pts]
        colour = f"C{i}"
        axes[0].plot(S, [p.seconds["total"] for p in pts], "o-", color=colour, label=m)
        for p in pts:
            axes[0].annotate(f"{p.nevd:.2f}", (p.n_states, p.seconds["total"]), textcoords="offset points",
                             xytext=(4, 4), fontsize=7, color=colour)
        for phase in PHASES:
            y = [max(p.seconds[phase], 1e-3) for p in pts]
            if max(p.seconds[phase] for p in pts) > 0:
                axes[1].plot(S, y, styles[phase], color=colour, marker=".", label=f"{m}: {PHASE_NAMES[phase]}")
        axes[2].errorbar(S, [p.nevd for p in pts], yerr=[p.nevd_std for p in pts], fmt="o-", color=colour,
                         capsize=3, label=m)
    axes[0].set(xscale="log", yscale="log", xlabel="states S", ylabel="wall time per run (s)",
                title="(a) total (labels: mean nEVD)")
    axes[1].set(xscale="log", yscale="log", xlabel="states S", ylabel="seconds (floor 1 ms)",
                title="(b) time split per method")
    axes[2].set(xscale="log", xlabel="states S", ylabel="nEVD (mean ± std over seeds)", title="(c) accuracy")
    axes[2].axhline(0.05, color="grey", lw=0.8, ls="--")
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=6, ncol=2)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


CAPTION = ("Crossover: wall time per run against the number of states (log axes; labels: mean nEVD), "
           "its split into training data, fit, inference and metrics, and the nEVD reached")


@register_section
class Crossover(ExperimentSection):
    """KD-BIRL against BIRL as the grid grows: figure, computed statement, table."""

    name = "crossover"
    order = 45

    def applies(self, exp: Experiment) -> bool:
        return (exp.sweep is not None and exp.sweep.get("key") == "env.size" and len(exp.groups) > 1
                and {"kdbirl", "birl"} <= set(exp.methods)  # and results that have its accuracy (not the oldest)
                and all("nevd" in rec["metrics"] for run in exp.results["runs"] for rec in run["methods"].values()))

    def render(self, exp: Experiment, ctx: ReportContext) -> list[str]:
        points = crossover_points(exp.results)
        image = ctx.image(crossover_figure(points), f"crossover_{exp.slug}.png", CAPTION)
        # one statement per KD-BIRL variant of the config (e.g. `kdbirl` tempered, `kdbirl@paper` plain)
        variants = [k for k in exp.methods if k == "kdbirl" or k.startswith("kdbirl@")]
        statements = [line for k in variants
                      for line in ([f"`{k}`: {crossover_statement(points, kdbirl=k)}", ""] if len(variants) > 1
                                   else [crossover_statement(points, kdbirl=k), ""])]
        return ["### Crossover with BIRL", "", *statements, image, "", f"*{CAPTION}.*", "",
                crossover_table(points), ""]
