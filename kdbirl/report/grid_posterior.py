"""The exact posterior on a parameter grid (the paper's Figure 2), for any method whose result has a ``grid``.

- ``fig2_<name>.png``: a panel per method with a ``grid`` record (``axes``: the two
  parameter axes, ``probs``: the posterior probabilities), with the true parameters (★),
  the posterior mean (✕) and, for a cosine reward distance, the true direction's ray;
- ``fig2_<name>_<name>....png``: the first such method of every experiment that has one.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kdbirl.report.figures import letter, plt
from kdbirl.report.registry import ExperimentSection, OverviewSection, ReportContext, register_section
from kdbirl.report.results import Experiment, joined_slug
from kdbirl.report.reward_maps import ALL_LINEAR_HEADING, figure_lines

CAPTION = "Figure 2 style: posterior on the β grid (★ true β, ✕ posterior mean)"


def _half_step(axis: np.ndarray) -> float:
    return float(abs(axis[1] - axis[0])) / 2 if len(axis) > 1 else 0.5


def _pair(v: Sequence[float]) -> str:
    return f"[{', '.join(f'{x:.2f}' for x in v)}]"


def grid_panel(ax: plt.Axes, exp: Experiment, key: str, tag: str) -> None:
    """One method's grid posterior on ``ax`` (first run of ``exp``)."""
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
    ax.set_title(f"({tag}) {exp.name}: {key} posterior on the β grid\n{exp.subtitle()}", fontsize=9)


def figure2(panels: Sequence[tuple[Experiment, str]]) -> plt.Figure:
    """A row of grid-posterior panels, one per ``(experiment, method key)``."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.8 * len(panels), 4.3), layout="constrained", squeeze=False)
    for i, (exp, key) in enumerate(panels):
        grid_panel(axes[0][i], exp, key, letter(i))
    return fig


@register_section
class GridPosterior(ExperimentSection):
    """Figure 2 for every method of the experiment whose result holds a ``grid`` record."""

    name = "fig2"
    order = 20

    def applies(self, exp: Experiment) -> bool:
        return bool(exp.methods_with("grid"))

    def render(self, exp: Experiment, ctx: ReportContext) -> list[str]:
        fig = figure2([(exp, k) for k in exp.methods_with("grid")])
        return figure_lines(CAPTION, ctx.image(fig, f"fig2_{exp.slug}.png", f"{CAPTION} ({exp.name})"))


@register_section
class AllGridPosteriors(OverviewSection):
    """Figure 2 across experiments, when several have a grid posterior."""

    name = "fig2-all"
    order = 20

    def applies(self, exps: Sequence[Experiment]) -> bool:
        return sum(bool(e.methods_with("grid")) for e in exps) > 1

    def render(self, exps: Sequence[Experiment], ctx: ReportContext) -> list[str]:
        gridded = [(e, e.methods_with("grid")[0]) for e in exps if e.methods_with("grid")]
        image = ctx.image(figure2(gridded), f"fig2_{joined_slug([e for e, _ in gridded])}.png",
                          "Figure 2 style, all linear experiments")
        return ctx.once("all-linear", ALL_LINEAR_HEADING) + [image + "\n"]
