"""The control-task section: AVRIL's protocol (apprentice return against expert trajectories)
and the discretisation's certificate, for runs that carry ``control``
(:func:`kdbirl.envs.control_eval.control_study`; the reward maps over the 2-D state space are
the comparison section's, drawn by :mod:`kdbirl.envs.control_plots`).

- ``apprentice_<name>.png``: per method, the discounted return under the true reward of
  the agent planning on its posterior-mean reward, against the number of expert
  trajectories (median over seeds, interquartile whiskers, a dot per seed), with the
  expert's and a random agent's returns;
- a table of the same numbers with the normalised score ``(R - R_random) / (R_expert - R_random)``
  and the gap ``(R_expert - R) / |R_expert|``;
- the certificate of the first run (value-iteration bound, Bellman residual off the nodes,
  predicted against simulated return, the refined grid's return).
"""
from __future__ import annotations

from typing import Any

from kdbirl.report.figures import plt
from kdbirl.report.numbers import fmt, mean, median_iqr
from kdbirl.report.registry import ReportContext, register_section
from kdbirl.report.results import Experiment
from kdbirl.report.studies import StudySection
from kdbirl.report.tables import md_table

CAPTION = "Apprentice return against expert trajectories (AVRIL's protocol)"


def _points(exp: Experiment) -> list[tuple[int, list[dict[str, Any]]]]:
    """``(expert trajectories, the runs' control records)`` per sweep value, in order."""
    out = []
    for _, runs in exp.groups:
        studies = [r["control"] for r in runs if "control" in r]
        if studies:
            out.append((int(studies[0]["expert_trajectories"]), studies))
    return out


def apprentice_figure(exp: Experiment) -> plt.Figure:
    """Return against trajectories, a line per method (medians, IQR whiskers, seed dots)."""
    points = _points(exp)
    xs = [n for n, _ in points]
    fig, ax = plt.subplots(figsize=(6.0, 4.0), layout="constrained")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, key in enumerate(exp.methods):
        spreads = [median_iqr([s["methods"][key]["return"] for s in studies if key in s["methods"]])
                   for _, studies in points]
        c = colors[i % len(colors)]
        ax.errorbar(xs, [s.median for s in spreads], yerr=[[s.median - s.q1 for s in spreads],
                                                          [s.q3 - s.median for s in spreads]],
                    marker="o", capsize=3, color=c, label=key)
        for x, s in zip(xs, spreads):
            ax.scatter([x] * len(s.points), s.points, s=8, color=c, alpha=0.4)
    for ref, style in (("expert_return", "k--"), ("random_return", "k:")):
        ax.plot(xs, [mean([s[ref] for s in studies]) for _, studies in points], style,
                label=ref.split("_")[0])
    ax.set_xlabel("expert trajectories")
    ax.set_ylabel("discounted return under the true reward")
    ax.legend(fontsize=8)
    ax.set_title(f"{exp.name}: apprentice return against expert trajectories (AVRIL's protocol)", fontsize=9)
    return fig


def apprentice_table(exp: Experiment) -> str:
    rows = []
    for n, studies in _points(exp):
        for key in exp.methods:
            recs = [s["methods"][key] for s in studies if key in s["methods"]]
            rows.append([str(n), f"`{key}`", fmt(mean([r["return"] for r in recs])),
                         fmt(mean([r["normalised"] for r in recs])), fmt(mean([r["gap"] for r in recs])),
                         fmt(mean([s["expert_return"] for s in studies])),
                         fmt(mean([s["random_return"] for s in studies]))])
    return md_table(["trajectories", "method", "return", "normalised", "gap to expert", "expert", "random"], rows)


def certificate_lines(cert: dict[str, Any] | None) -> list[str]:
    if not cert:
        return []
    rows = [["states", str(cert["states"])],
            ["value-iteration error bound", fmt(cert["value_error_bound"])],
            ["Bellman residual off the nodes (max / mean)",
             f"{fmt(cert['bellman_residual_max'])} / {fmt(cert['bellman_residual_mean'])}"],
            ["value scale max abs R / (1 - gamma)", fmt(cert["value_scale"])],
            ["predicted vs simulated return", f"{fmt(cert['predicted_return'])} vs {fmt(cert['continuous_return'])}"
             f" (gap {fmt(cert['prediction_gap'])} of the scale)"]]
    if cert.get("refined_return") is not None:
        rows.append([f"refined grid ({cert['refined_states']} states) return",
                     f"{fmt(cert['refined_return'])} (gap {fmt(cert['refinement_gap'])} of the scale)"])
    return ["Discretisation certificate for the true reward (first run):", "",
            md_table(["quantity", "value"], rows), ""]


@register_section
class ControlSection(StudySection):
    name = "control"
    key = "control"

    def render(self, exp: Experiment, ctx: ReportContext) -> list[str]:
        lines = ["### Control task: apprentice return", "",
                 ctx.image(apprentice_figure(exp), f"apprentice_{exp.slug}.png", CAPTION), "",
                 apprentice_table(exp), ""]
        return lines + certificate_lines(exp.first_run.get("control", {}).get("certificate"))
