"""The metric and timing tables of each experiment (mean ± sample std over seeds, per sweep value)."""
from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

from kdbirl.report.numbers import finite, fmt, mean_pm_std
from kdbirl.report.registry import ExperimentSection, ReportContext, register_section
from kdbirl.report.results import Experiment, per_method

METRIC_LABELS = {
    "evd": "EVD ↓", "evd_posterior": "posterior EVD ↓", "nevd": "nEVD ↓", "action_loss": "0-1 action loss ↓",
    "pearson": "Pearson r ↑", "epic": "EPIC distance ↓", "cosine": "cosine(β̂, β) ↑",
    "w1_reference": "W1 to reference ↓", "evd_posterior_se": "posterior EVD s.e.",
    "evd_posterior_samples": "posterior EVD samples",
    "w1_exact_rewards": "W1 to exact, rewards ↓", "w1_exact_params": "W1 to exact, parameters ↓",
    "nevd_minus_exact": "nEVD − exact's",
}
METRIC_ORDER = ("evd", "evd_posterior", "evd_posterior_se", "evd_posterior_samples", "nevd", "nevd_minus_exact",
                "action_loss", "pearson", "epic", "cosine", "coverage", "w1_reference", "w1_exact_rewards",
                "w1_exact_params")
TIMINGS = ("data", "fit", "sample", "total")


def metric_label(key: str) -> str:
    """The row label of a metric key (``coverage_90`` -> ``90% coverage (target 0.9)``)."""
    m = re.fullmatch(r"coverage_(\d+)(_up_to_scale)?", key)
    if m:
        return f"{m.group(1)}% coverage{' up to scale' if m.group(2) else ''} (target {int(m.group(1)) / 100:g})"
    return METRIC_LABELS.get(key, key)


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def metric_keys(runs: Sequence[dict[str, Any]]) -> list[str]:
    """Every metric key of the runs: the known ones in a fixed order, then the rest alphabetically."""
    def rank(key: str) -> tuple[int, str]:
        base = "coverage" if re.fullmatch(r"coverage_\d+(_up_to_scale)?", key) else key
        return (METRIC_ORDER.index(base) if base in METRIC_ORDER else len(METRIC_ORDER), key)

    return sorted({m for r in runs for rec in r["methods"].values() for m in rec["metrics"]}, key=rank)


def metrics_table(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """Markdown table: a row per metric, a column per method, ``mean ± std`` over the runs (seeds)."""
    rows = [[metric_label(m)] + [mean_pm_std(per_method(runs, k, lambda rec, m=m: rec["metrics"].get(m)))
                                 if any(m in r["methods"].get(k, {}).get("metrics", {}) for r in runs) else "—"
                                 for k in methods]
            for m in metric_keys(runs)]
    return md_table(["metric"] + [f"`{k}`" for k in methods], rows)


def timings_table(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str:
    """Markdown table: a row per phase (data, fit, sample, total), seconds as ``mean ± std``,
    then ``metrics`` (the harness's scoring of each posterior, not in ``total``) where recorded."""
    phases = [*TIMINGS, *(["metrics"] if any("metrics" in rec["runtime_s"] for r in runs
                                             for rec in r["methods"].values()) else [])]
    rows = [[f"{phase} (s)"] + [mean_pm_std(per_method(runs, k, lambda rec, p=phase: rec["runtime_s"].get(p)))
                                for k in methods] for phase in phases]
    return md_table(["phase"] + [f"`{k}`" for k in methods], rows)


def whole_run_text(runs: Sequence[dict[str, Any]], results: dict[str, Any]) -> str:
    """One sentence on the whole runs' wall time (``run_s``, and the invocation's ``wall_s``), or ``""``."""
    run_s = finite([r.get("run_s") for r in runs])
    parts = []
    if run_s:
        parts.append(f"a whole run (inputs, every method, every metric) took {mean_pm_std(run_s)} s per seed")
    if results.get("wall_s") is not None:
        parts.append(f"the `kdbirl run` that wrote these results took {fmt(results['wall_s'])} s in all "
                     f"({results.get('executor', 'an executor')})")
    return ("; ".join(parts)[:1].upper() + "; ".join(parts)[1:] + ".") if parts else ""


def exact_reference_text(runs: Sequence[dict[str, Any]]) -> str:
    """The exact posterior's line (``metrics.reference: exact``): how it was computed, its own nEVD,
    and what the W1 rows measure; ``""`` without one."""
    refs = [r["reference"] for r in runs if isinstance(r.get("reference"), dict) and "nevd" in r["reference"]]
    if not refs:
        return ""
    how = ("on a grid over the prior box" if refs[0].get("sampler") == "grid"
           else "by random-walk Metropolis chains started at the truth")
    r_hat = finite([ref.get("r_hat_max") for ref in refs])
    return (f"Exact posterior: the expert model's own likelihood (its agent, solved for every reward) times the prior, "
            f"{how}; its posterior-mean reward's nEVD {mean_pm_std([ref['nevd'] for ref in refs])}"
            + (f", chains' largest R-hat {fmt(max(r_hat))}" if r_hat else "")
            + ". W1 to exact: each method's Wasserstein-1 distance to it (rewards: mean over states of the "
            "marginals'; parameters: mean over the parameters' marginals); nEVD − exact's: a method's nEVD less "
            "the exact posterior's on the same data (below 0: better than the exact posterior's mean, by luck).")


def reference_key(runs: Sequence[dict[str, Any]], methods: Sequence[str]) -> str | None:
    """The method the others' ``w1_reference`` is measured against: the one result without it."""
    has = {k: any("w1_reference" in r["methods"].get(k, {}).get("metrics", {}) for r in runs) for k in methods}
    without = [k for k in methods if not has[k]]
    return without[0] if any(has.values()) and len(without) == 1 else None


@register_section
class MetricTables(ExperimentSection):
    """Metrics and timings per sweep value: every method, every seed."""

    name = "tables"
    order = 90

    def applies(self, exp: Experiment) -> bool:
        return True

    def render(self, exp: Experiment, ctx: ReportContext) -> list[str]:
        lines: list[str] = []
        for value, runs in exp.groups:
            n = len(runs)
            where = f" ({exp.group_title(value)})" if value is not None else ""
            lines += [f"### Metrics{where}", "",
                      f"Mean ± sample std over {n} seed{'s' * (n != 1)} "
                      f"({', '.join(str(r['seed']) for r in runs)}); ↓ lower is better, ↑ higher is better.", "",
                      metrics_table(runs, exp.methods), ""]
            ref = reference_key(runs, exp.methods)
            if ref:
                lines += [f"W1 to reference: mean over states of the Wasserstein-1 distance between each state's "
                          f"reward marginal and that of `{ref}`.", ""]
            exact = exact_reference_text(runs)
            if exact:
                lines += [exact, ""]
            data_s = finite([r.get("expert_data_s") for r in runs])
            lines += [f"### Timings{where}", "", "Wall time in seconds, mean ± sample std over seeds"
                      + (f"; expert demonstrations took {mean_pm_std(data_s)} s per seed, shared by all methods"
                         if data_s else "") + ".", "", timings_table(runs, exp.methods), ""]
            whole = whole_run_text(runs, exp.results)
            if whole:
                lines += [whole, ""]
        return lines
