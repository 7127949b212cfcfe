"""The experiment summary: the overview table of all experiments, and each experiment's header.

The header states the reward and the methods and a computed headline per sweep value:
the method with the lowest mean EVD and the one with the fastest mean total time.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from kdbirl.report.numbers import fmt, mean, value_text
from kdbirl.report.registry import ExperimentSection, OverviewSection, ReportContext, register_section
from kdbirl.report.results import Experiment, per_method
from kdbirl.report.tables import md_table


def _lowest(scores: dict[str, float]) -> tuple[list[str], float]:
    """The methods tied at the lowest finite score (relative tolerance 1e-9) and that score."""
    ok = {k: v for k, v in scores.items() if math.isfinite(v)}
    if not ok:
        return [], math.nan
    best = min(ok.values())
    tol = 1e-12 + 1e-9 * abs(best)
    return [k for k, v in ok.items() if abs(v - best) <= tol], best


def _names(keys: Sequence[str]) -> str:
    quoted = [f"`{k}`" for k in keys]
    return quoted[0] if len(quoted) == 1 else "a tie between " + ", ".join(quoted[:-1]) + " and " + quoted[-1]


def headline(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """One sentence: the method with the lowest mean EVD and the one with the fastest mean total time."""
    evd = {k: mean(per_method(runs, k, lambda rec: rec["metrics"].get("evd"))) for k in methods}
    total = {k: mean(per_method(runs, k, lambda rec: rec["runtime_s"]["total"])) for k in methods}
    n = len({r["seed"] for r in runs})
    parts = []
    winners, best = _lowest(evd)
    if winners:
        rest = sorted((v, k) for k, v in evd.items() if k not in winners and math.isfinite(v))
        nxt = f"; next `{rest[0][1]}` at {fmt(rest[0][0])}" if rest else ""
        parts.append(f"lowest mean EVD: {_names(winners)} ({fmt(best)}{nxt})")
    else:
        parts.append("lowest mean EVD: none (no finite EVD)")
    winners, best = _lowest(total)
    if winners:
        slowest = max((v, k) for k, v in total.items() if math.isfinite(v))
        slow = f"; slowest `{slowest[1]}` at {fmt(slowest[0])} s" if slowest[1] not in winners else ""
        parts.append(f"fastest mean total time: {_names(winners)} ({fmt(best)} s{slow})")
    return f"**Headline** (mean over {n} seed{'s' * (n != 1)}): " + "; ".join(parts) + "."


def _summary_table(exps: Sequence[Experiment]) -> str:
    rows = []
    for e in exps:
        c = e.config
        values = ", ".join(value_text(v) for v in e.sweep.get("values", [])) if e.sweep else ""
        # the expert's data: pairs, or whole trajectories where the config counts those;
        # environments other than Gridworld have no grid side: their name stands in that column
        n_key = "demos.expert_trajectories" if c["demos"].get("expert_trajectories") is not None else "demos.expert_pairs"
        cells = [f"{values} (swept)" if e.sweep and e.sweep["key"] == key
                 else value_text(c[key.split(".")[0]].get(key.split(".")[1], c["env"].get("name", "—")))
                 for key in ("env.size", n_key, "demos.training_pairs", "demos.training_rewards")]
        if n_key == "demos.expert_trajectories":
            cells[1] += " trajectories"
        sweep = f"{e.sweep['key']} ∈ {{{values}}}" if e.sweep else "—"
        rows.append([f"`{e.slug}`", e.reward_summary(), *cells, ", ".join(str(s) for s in c["seeds"]),
                     ", ".join(f"`{k}`" for k in c["methods"]), sweep])
    return md_table(["experiment", "reward", "grid size l", "expert pairs n", "training pairs m",
                     "training rewards K", "seeds", "methods", "sweep"], rows)


def _versions_table(exps: Sequence[Experiment]) -> str:
    packages = list(dict.fromkeys(p for e in exps for p in e.results["versions"]))
    rows = [[f"`{e.slug}`"] + [str(e.results["versions"].get(p, "—")) for p in packages] for e in exps]
    return md_table(["experiment"] + packages, rows)


@register_section
class ExperimentsOverview(OverviewSection):
    """The table of all experiments (config summary) and their package versions."""

    name = "experiments"
    order = 0

    def applies(self, exps: Sequence[Experiment]) -> bool:
        return True

    def render(self, exps: Sequence[Experiment], ctx: ReportContext) -> list[str]:
        return ["## Experiments", "", _summary_table(exps), "", "### Versions", "", _versions_table(exps), ""]


@register_section
class ExperimentHeader(ExperimentSection):
    """``## Experiment `name```, the reward and methods, and the headline per sweep value."""

    name = "header"
    order = 0

    def applies(self, exp: Experiment) -> bool:
        return True

    def render(self, exp: Experiment, ctx: ReportContext) -> list[str]:
        lines = [f"## Experiment `{exp.slug}`", "", f"Reward: {exp.reward_summary()}; methods: "
                 + ", ".join(f"`{k}`" for k in exp.methods) + ".", ""]
        for value, runs in exp.groups:
            prefix = f"{exp.group_title(value)}: " if value is not None else ""
            lines += [f"- {prefix}{headline(runs, exp.methods)}" if exp.sweep else headline(runs, exp.methods)]
        lines.append("")
        return lines
