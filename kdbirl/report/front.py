"""The report's first lines: a summary a newcomer can act on.

Computed from the results, never written by hand: per method, over every experiment with a true
reward, the mean normalised EVD of its posterior-mean reward, its 90 % coverage, its mean time
and how often it had the lowest mean EVD; the SBC verdicts where a calibration study is attached;
then which method the figures support and which figures to open first. A peer that beats KD-BIRL
is named as such.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from kdbirl.report.numbers import fmt, mean
from kdbirl.report.registry import OverviewSection, ReportContext, register_section
from kdbirl.report.results import Experiment, per_method
from kdbirl.report.tables import md_table

NEVD_TIE = 1e-6  # nEVDs this close are a tie (both are the expert's value up to the solver's tolerance)
SBC_P = 0.01  # the calibration verdict used across docs/calibration.md: chi-square p >= 0.01 ...
SBC_MRL = 0.8  # ... and a mean resultant length (contraction of the direction) >= 0.8
DESCRIPTIONS = {
    "kdbirl": "KD-BIRL, the library's default (calibrated CKDE, tempered SMC)",
    "kdbirl@grid": "the default KD-BIRL likelihood on the exact parameter grid",
    "kdbirl@paper": "KD-BIRL as published (plain CKDE, NUTS)",
    "birl": "classical BIRL (PolicyWalk; plans for every reward)",
    "avril": "AVRIL (variational Bayesian IRL)",
    "maxent": "MaxEnt IRL (maximum causal entropy; a point estimate, no coverage)",
    "npe": "neural posterior estimation (sbi, amortised)",
    "nle": "neural likelihood estimation (sbi; tempered like KD-BIRL)",
}


def _nevd(x: float) -> str:
    """nEVD as text; below the tie tolerance it is the expert's value: ``0``."""
    return "0" if math.isfinite(x) and abs(x) < NEVD_TIE else fmt(x)


def _headline_coverage(run: dict[str, Any], key: str) -> float | None:
    """A method's 90 % coverage in one run, for the summary: of the unit-norm reward vector where the
    harness recorded it (a family seen only up to scale, :func:`kdbirl.metrics.summarize`), else of
    the state rewards, except where the truth lies on the prior box's boundary (the harness's
    ``truth_on_prior_boundary``: no central interval inside the box holds it), which is left out."""
    rec = run["methods"].get(key)
    if rec is None:
        return None
    m = rec["metrics"]
    if "coverage_90_up_to_scale" in m:
        return m["coverage_90_up_to_scale"]
    return None if run.get("truth_on_prior_boundary") else m.get("coverage_90")


def method_summary(exps: Sequence[Experiment]) -> dict[str, dict[str, Any]]:
    """Per method key: mean nEVD, mean 90 % coverage, mean total seconds, experiments won, experiments run,
    and ``w1_exact``: its mean W1 to the exact posterior per experiment (slug) that computed it."""
    out: dict[str, dict[str, Any]] = {}
    for exp in exps:
        runs = [r for _, rs in exp.groups for r in rs if r.get("true_reward") is not None]
        if not runs:
            continue
        scores = {k: mean(per_method(runs, k, lambda rec: rec["metrics"].get("nevd"))) for k in exp.methods}
        finite = {k: v for k, v in scores.items() if math.isfinite(v)}
        best = min(finite.values()) if finite else math.nan
        for k in exp.methods:
            row = out.setdefault(k, {"nevd": [], "coverage": [], "seconds": [], "w1_exact": {}, "won": 0,
                                     "experiments": 0})
            row["experiments"] += 1
            row["nevd"].append(scores[k])
            row["coverage"].append(mean([_headline_coverage(r, k) for r in runs]))
            w1 = mean(per_method(runs, k, lambda rec: rec["metrics"].get("w1_exact_rewards")))
            if math.isfinite(w1):
                row["w1_exact"][exp.slug] = w1
            row["seconds"].append(mean(per_method(runs, k, lambda rec: rec["runtime_s"]["total"])))
            row["won"] += int(k in finite and finite[k] <= best + NEVD_TIE)
    for row in out.values():
        for key in ("nevd", "coverage", "seconds"):
            row[key] = mean(row[key])
    return out


def sbc_verdicts(exps: Sequence[Experiment]) -> dict[str, dict[str, Any]]:
    """Per method key of every attached ``sbc.json``: headline quantity, p, MRL, 90 % coverage, passed."""
    out: dict[str, dict[str, Any]] = {}
    for exp in exps:
        sbc = exp.results.get("sbc")
        if not sbc:
            continue
        for key, m in sbc["methods"].items():
            q = m["quantities"][m["headline"]]
            p, mrl = q["chi_square"]["p"], q.get("contraction")
            cov = q.get("coverage", {}).get("0.9")
            passed = p >= SBC_P and (mrl is None or q.get("contraction_kind") != "mean resultant length" or mrl >= SBC_MRL)
            out[key] = {"quantity": m["headline"], "p": p, "mrl": mrl, "coverage": cov, "sims": m["sims"],
                        "passed": passed, "study": sbc["config"]["name"]}
    return out


def recommendation(summary: dict[str, dict[str, Any]], verdicts: dict[str, dict[str, Any]]) -> list[str]:
    """Sentences: the most accurate method, how the default KD-BIRL compares, what calibration says."""
    ranked = sorted((row["nevd"], k) for k, row in summary.items() if math.isfinite(row["nevd"]))
    lines = []
    if ranked:
        top = [k for v, k in ranked if v <= ranked[0][0] + NEVD_TIE]
        who = ", ".join(f"`{k}`" for k in top)
        lines.append(f"- Most accurate on these problems (mean nEVD over the experiments each ran): {who} "
                     f"({_nevd(ranked[0][0])}" + (", a tie" if len(top) > 1 else "") + ").")
    if "kdbirl" in summary:
        kd = summary["kdbirl"]
        peers = [k for k in summary if not k.startswith("kdbirl")]
        better = [k for k in peers if math.isfinite(summary[k]["nevd"]) and summary[k]["nevd"] < kd["nevd"] - NEVD_TIE]
        faster = [k for k in peers if math.isfinite(summary[k]["seconds"]) and summary[k]["seconds"] < kd["seconds"]]
        gap = abs(kd["coverage"] - 0.9) if math.isfinite(kd["coverage"]) else math.inf
        covered = [k for k in peers if math.isfinite(summary[k]["coverage"]) and abs(summary[k]["coverage"] - 0.9) < gap]
        lines.append(f"- Default KD-BIRL (`kdbirl`): mean nEVD {_nevd(kd['nevd'])}, 90 % coverage {fmt(kd['coverage'])}, "
                     f"{fmt(kd['seconds'])} s per run. "
                     + (f"More accurate here: {', '.join(f'`{k}`' for k in better)}. " if better else
                        "No peer here is more accurate. ")
                     + (f"Faster here: {', '.join(f'`{k}`' for k in faster)}. " if faster else "No peer here is faster. ")
                     + (f"90 % coverage closer to 0.9 here: {', '.join(f'`{k}`' for k in covered)}."
                        if covered else ""))
    with_w1 = {k: row["w1_exact"] for k, row in summary.items() if row.get("w1_exact")}
    common = set.intersection(*(set(v) for v in with_w1.values())) if with_w1 else set()
    if common:  # one set of experiments for every method ranked, so that no method is judged on easier ones
        near = sorted((mean([w[e] for e in common]), k) for k, w in with_w1.items())
        order = ", ".join(f"`{k}` ({fmt(v)})" for v, k in near)
        lines.append("- Closest to the exact posterior of the expert model (`metrics.reference: exact`; W1 over the "
                     f"state rewards, mean over {', '.join(f'`{e}`' for e in sorted(common))}, where every method "
                     f"computed it): {order}.")
    if verdicts:
        passed = [k for k, v in verdicts.items() if v["passed"]]
        failed = [k for k, v in verdicts.items() if not v["passed"]]
        lines.append("- Calibration (SBC): " + (f"passes for {', '.join(f'`{k}`' for k in passed)}" if passed else "no method passes")
                     + (f"; fails for {', '.join(f'`{k}`' for k in failed)}" if failed else "") + ".")
        if "kdbirl" in passed:
            lines.append("- Use `kdbirl` (`from kdbirl import KDBIRL`) where you need a posterior you can trust "
                         "(intervals, bounds, robust policies); compare its accuracy and time with the peers above.")
    return lines


@register_section
class FrontSummary(OverviewSection):
    """``## Summary``: which method to use, how it compares, what to look at."""

    name = "front"
    order = -10

    def applies(self, exps: Sequence[Experiment]) -> bool:
        return any(r.get("true_reward") is not None for e in exps for r in e.results["runs"])

    def render(self, exps: Sequence[Experiment], ctx: ReportContext) -> list[str]:
        summary, verdicts = method_summary(exps), sbc_verdicts(exps)
        rows = []
        for k, row in summary.items():
            v = verdicts.get(k)
            sbc = "—" if v is None else f"{'pass' if v['passed'] else 'FAIL'} (p = {v['p']:.2g}, {v['sims']} sims)"
            rows.append([f"`{k}`", DESCRIPTIONS.get(k, DESCRIPTIONS.get(k.split("@")[0], "")), _nevd(row["nevd"]),
                         fmt(row["coverage"]) if math.isfinite(row["coverage"]) else "—", fmt(row["seconds"]),
                         f"{row['won']} / {row['experiments']}", sbc])
        lines = ["## Summary", "", *recommendation(summary, verdicts), "",
                 md_table(["method", "what it is", "mean nEVD", "90 % coverage", "mean s per run",
                           "lowest EVD in", "SBC"], rows), "",
                 "nEVD: the expected value difference of the posterior-mean reward's policy, normalised by the "
                 "uniform policy's (0 is the expert's value, 1 is no better than random); coverage: the share of "
                 "states whose true reward lies in the central 90 % posterior interval; for a reward family seen "
                 "only up to a positive scale (linear and feature rewards under the cosine distance, whose "
                 "likelihood leaves the scale to the prior), of the unit-norm reward vector (the metrics tables "
                 "give both); runs whose true parameters lie on the prior box's boundary (Figure 3's 0 / 1 reward) "
                 "are left out of it, since no central interval inside the box holds them. Look first at the reward "
                 "maps of each experiment (true reward, posterior means), the grid posteriors (Figure 2 style) and, "
                 "where present, the calibration figures.", ""]
        return lines
