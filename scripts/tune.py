"""The tuning rule of docs/tuning.md, for every method, on a dev config (issue 24, item 3).

A dev config (``configs/<family>-dev-<method or all>.yaml``) lists candidate settings as
methods keys ``NAME@TAG`` (``birl@a100-s0.2``, ``kdbirl@h0.01``...); the keys of one
method ``NAME`` compete. Every key runs on every dev truth (the config's seeds; every
value of its sweep, e.g. ``env.size``), on the same expert data, and the script records
the nEVD of the posterior mean and the CPU and wall seconds of the fit. Then, per sweep
value and method, and once more with every size's truths pooled (``all``: the family's
choice, as one setting serves a sweep over sizes), the rule stated before looking: among
the candidates run on every truth whose mean CPU seconds per run are within
``--budget-s`` (CPU, not wall: the fits are single-threaded, and on the shared machine
the others' load stretches wall time 2-5x), the lowest mean nEVD; the candidates within
one standard error of it tie, and the cheapest of those is chosen. Costs within 25 % are
the same cost (candidates doing the same nominal work, such as BIRL's chains of one
length, differ only by noise); among those the smaller ``alpha`` wins (the rule's own
second tie-break), then the current (untagged) setting.

Results go to ``--out`` (JSON, written atomically after every run, so an interrupted
grid resumes where it stopped: cells already there are not run again), and the table
is printed in Markdown for docs/tuning.md.

``--stop-at-cpu-s X`` stops a fit once its CPU time passes ``X`` (a CPU-time timer,
``signal.ITIMER_PROF``, checked between Python operations, so a long native call ends
first): the cell is recorded as stopped, with no nEVD, counts as over the budget, and
the candidate is not run on the other truths of that value (choose ``X`` above the budget;
right above it only for candidates whose cost does not depend on the truth, such as NPE's
and NLE's simulations and training). For methods whose cost on a problem is unknown
beforehand (NPE and NLE on ICU-Sepsis), so that one of them cannot hold the shared
machine for long.

    PYTHONPATH=$PWD python scripts/tune.py --config configs/gridworld-features-dev-all.yaml \\
        --budget-s 60 --out runs/tune/gridworld-features.json
    PYTHONPATH=$PWD python scripts/tune.py --config ... --out ... --table-only
"""
from __future__ import annotations

import argparse
import math
import signal
import time
from pathlib import Path

import numpy as np

from kdbirl.config import load_config
from kdbirl.harness import make_problem, run_inputs
from kdbirl.io import atomic_write_text, dumps_json, read_json_object
from kdbirl.methods import get_method
from kdbirl.metrics import normalized_evd
from kdbirl.threads import use_single_thread


COST_TIE = 0.25
"""Mean CPU seconds within 25 % of the cheapest tied candidate's count as the same cost."""


class _Stopped(BaseException):
    """A fit ran past ``--stop-at-cpu-s`` (a BaseException: no ``except Exception`` in a method swallows it)."""


def _raise_stopped(signum, frame):
    raise _Stopped


def _fit_within(method, problem, seed: int, stop_cpu_s: float | None):
    """``method.fit``, stopped with :class:`_Stopped` once it has used ``stop_cpu_s`` CPU seconds."""
    if stop_cpu_s is None:
        return method.fit(problem, seed=seed, show_progress=False)
    previous = signal.signal(signal.SIGPROF, _raise_stopped)
    signal.setitimer(signal.ITIMER_PROF, stop_cpu_s)
    try:
        return method.fit(problem, seed=seed, show_progress=False)
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0)
        signal.signal(signal.SIGPROF, previous)


def cell_id(value, key: str, seed: int) -> str:
    return f"{value}|{key}|{seed}"


def run_grid(cfg, out: Path, keys: list[str] | None, budget_s: float | None,
             only_values: list[str] | None = None, stop_cpu_s: float | None = None) -> dict:
    """Every (sweep value, key, seed) cell not yet in ``out``; returns the records."""
    data = read_json_object(out) or {"config": cfg.name, "cells": {}}
    cells = data["cells"]
    values = cfg.sweep.values if cfg.sweep is not None else [None]
    for value in values:
        if only_values is not None and str(value) not in only_values:
            continue
        vcfg = cfg.with_sweep_value(value) if value is not None else cfg
        settings = {k: s for k, s in vcfg.method_settings().items() if keys is None or k in keys}
        for seed in vcfg.seeds:
            todo = [k for k in settings if cell_id(value, k, seed) not in cells]
            if not todo:
                continue
            inputs = run_inputs(vcfg, seed)
            problem, _ = make_problem(vcfg, inputs.model, inputs.family, inputs.reward, seed)
            for key in todo:
                # a candidate already over budget on earlier truths of this value is not run again
                done = [c["cpu_seconds"] for c in cells.values()
                        if c["value"] == value and c["key"] == key and "cpu_seconds" in c]
                if budget_s is not None and done and np.mean(done) > 2 * budget_s:
                    continue
                if any(c.get("stopped") for c in cells.values() if c["value"] == value and c["key"] == key):
                    continue  # over the budget on an earlier truth already
                method = get_method(key.split("@", 1)[0])(settings[key])
                t0, c0 = time.perf_counter(), time.process_time()
                try:
                    post = _fit_within(method, problem, seed, stop_cpu_s)
                except _Stopped:
                    cells[cell_id(value, key, seed)] = {
                        "value": value, "key": key, "seed": seed, "nevd": None, "stopped": True,
                        "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
                        "accept_prob": None, "settings": settings[key].model_dump(exclude_defaults=True),
                    }
                    print(dumps_json(cells[cell_id(value, key, seed)]), flush=True)
                    atomic_write_text(out, dumps_json(data, indent=1))
                    continue
                secs, cpu = time.perf_counter() - t0, time.process_time() - c0
                nevd = float(normalized_evd(inputs.model, inputs.reward, post.mean_reward))
                diag = post.diagnostics or {}
                accept = diag.get("accept_prob")
                cells[cell_id(value, key, seed)] = {
                    "value": value, "key": key, "seed": seed, "nevd": nevd, "seconds": secs, "cpu_seconds": cpu,
                    "accept_prob": float(np.mean(accept)) if accept is not None else None,
                    "settings": settings[key].model_dump(exclude_defaults=True),
                }
                print(dumps_json(cells[cell_id(value, key, seed)]), flush=True)
                atomic_write_text(out, dumps_json(data, indent=1))
    return data


def summarise(data: dict, budget_s: float | None) -> tuple[list[dict], dict]:
    """Rows per (value, key) and the rule's choice per (value, method name)."""
    groups: dict[tuple, list[dict]] = {}
    values = {c["value"] for c in data["cells"].values()}
    for c in data["cells"].values():
        groups.setdefault((c["value"], c["key"]), []).append(c)
        if len(values) > 1:  # the family's choice: every size's truths pooled
            groups.setdefault(("all", c["key"]), []).append(c)
    rows = []
    for (value, key), cs in groups.items():
        cs = sorted(cs, key=lambda c: (str(c["value"]), c["seed"]))
        if any(c.get("stopped") for c in cs):  # over the budget: shown, never chosen
            rows.append({"value": value, "key": key, "method": key.split("@", 1)[0], "stopped": True,
                         "seeds": [c["seed"] for c in cs], "nevd": [], "mean_nevd": math.nan, "se": math.nan,
                         "mean_s": float(np.mean([c["seconds"] for c in cs])),
                         "mean_cpu_s": float(np.mean([c["cpu_seconds"] for c in cs])), "accept": [], "alpha": 0.0})
            continue
        nevd = np.array([c["nevd"] for c in cs])
        rows.append({
            "value": value, "key": key, "method": key.split("@", 1)[0], "seeds": [c["seed"] for c in cs],
            "nevd": nevd.tolist(), "mean_nevd": float(nevd.mean()),
            "se": float(nevd.std(ddof=1) / math.sqrt(len(nevd))) if len(nevd) > 1 else float("nan"),
            "mean_s": float(np.mean([c["seconds"] for c in cs])),
            # the budget's measure: CPU seconds of the (single-threaded) fit, which the other
            # sessions' load on the shared machine inflates far less than wall time
            "mean_cpu_s": float(np.mean([c.get("cpu_seconds", c["seconds"]) for c in cs])),
            "accept": [c["accept_prob"] for c in cs if c["accept_prob"] is not None],
            "alpha": float(cs[0]["settings"].get("alpha", 0.0)),
        })
    full = {}
    for r in rows:
        full.setdefault((r["value"], r["method"]), []).append(r)
    chosen = {}
    for (value, name), rs in full.items():
        rs = [r for r in rs if not r.get("stopped")]
        if not rs:
            continue
        n_max = max(len(r["nevd"]) for r in rs)
        # only candidates run on every dev truth, within the budget
        ok = [r for r in rs if len(r["nevd"]) == n_max and (budget_s is None or r["mean_cpu_s"] <= budget_s)]
        if not ok:
            continue
        best = min(ok, key=lambda r: r["mean_nevd"])
        se = 0.0 if math.isnan(best["se"]) else best["se"]
        tied = [r for r in ok if r["mean_nevd"] <= best["mean_nevd"] + se]
        cheapest = min(r["mean_cpu_s"] for r in tied)
        # equally cheap: within COST_TIE of the cheapest (same nominal work, e.g. one chain length;
        # the CPU seconds then differ by noise): the smaller alpha, then the current (untagged) setting
        same_cost = [r for r in tied if r["mean_cpu_s"] <= cheapest * (1 + COST_TIE)]
        pick = min(same_cost, key=lambda r: (r["alpha"], "@" in r["key"], r["mean_cpu_s"]))
        chosen[(value, name)] = {"best": best["key"], "chosen": pick["key"]}
    return rows, chosen


def markdown(rows: list[dict], chosen: dict) -> str:
    lines = ["| size / value | setting | nEVD per truth | mean nEVD | s.e. | mean CPU s | mean wall s |",
             "|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (str(r["value"]), r["key"])):
        mark = " **(chosen)**" if chosen.get((r["value"], r["method"]), {}).get("chosen") == r["key"] else ""
        if r.get("stopped"):
            lines.append(f"| {r['value']} | `{r['key']}` | stopped at {r['mean_cpu_s']:.0f} CPU s "
                         f"(truth {r['seeds'][0]}) | - | - | {r['mean_cpu_s']:.1f} | {r['mean_s']:.1f} |")
            continue
        lines.append(f"| {r['value']} | `{r['key']}`{mark} | {', '.join(f'{x:.3f}' for x in r['nevd'])} | "
                     f"{r['mean_nevd']:.3f} | {r['se']:.3f} | {r['mean_cpu_s']:.1f} | {r['mean_s']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", required=True)
    p.add_argument("--out", required=True, help="JSON of the cells (resumed if it exists)")
    p.add_argument("--keys", nargs="+", default=None, help="run only these methods keys")
    p.add_argument("--values", nargs="+", default=None, help="run only these sweep values")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="override the config's seeds")
    p.add_argument("--budget-s", type=float, default=None, help="time budget: mean seconds per run")
    p.add_argument("--stop-at-cpu-s", type=float, default=None,
                   help="stop a fit past this many CPU seconds (recorded as stopped, over the budget)")
    p.add_argument("--table-only", action="store_true", help="no runs; the table of --out")
    args = p.parse_args()
    use_single_thread()
    cfg = load_config(args.config)
    if args.seeds is not None:
        cfg = cfg.model_copy(update={"seeds": args.seeds})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    data = read_json_object(out) if args.table_only else run_grid(cfg, out, args.keys, args.budget_s, args.values, args.stop_at_cpu_s)
    rows, chosen = summarise(data, args.budget_s)
    print(markdown(rows, chosen))
    for (value, name), c in sorted(chosen.items(), key=lambda kv: str(kv[0])):
        print(f"{value} {name}: best {c['best']}, chosen {c['chosen']}")


if __name__ == "__main__":
    main()
