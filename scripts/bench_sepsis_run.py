"""ICU-Sepsis with a synthetic truth, one seed, serial, issue 25's three methods at the config's defaults:
the whole run's wall time and each method's metric time against its own (needs kdbirl[sepsis]).

The three are KD-BIRL, BIRL and AVRIL (``--methods``; the config also runs MaxEnt and NPE since
issue 24, which the issue-25 figures did not include).

Issue 25's targets: 150 s or less in all, the metrics at most 10 % of each method's run
(``metrics / (total + metrics)``). With ``--reference DIR`` the same run is made first with the
code of another checkout (``PYTHONPATH=DIR``, e.g. the commit before the direct solve); each side
runs in a fresh process, so both sets of figures come from the same machine state.

``python scripts/bench_sepsis_run.py [--config configs/sepsis-synthetic.yaml] [--seed 0] [--reference DIR] [--methods ...]
[--repeats N]``
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


ISSUE25_METHODS = ["kdbirl", "birl", "avril"]


def run(config: str, seed: int, methods: list[str] | None = None) -> dict:
    """One seed of ``config`` (only its ``methods`` keys, if given) through :func:`kdbirl.harness.run_one`:
    wall seconds and per-method figures."""
    from kdbirl.threads import use_single_thread

    use_single_thread()
    from kdbirl.config import load_config
    from kdbirl.harness import run_one

    cfg = load_config(config)
    if methods is not None:
        cfg = cfg.model_copy(update={"methods": {k: v for k, v in cfg.methods.items() if k in methods}})
    t0 = time.perf_counter()
    entry = run_one(cfg, seed, show_progress=False)
    wall = time.perf_counter() - t0
    methods = {k: {"total": m["runtime_s"]["total"], "metrics": m["runtime_s"]["metrics"],
                   "nevd": m["metrics"]["nevd"], "evd_posterior": m["metrics"]["evd_posterior"],
                   "solves": m["diagnostics"].get("mdp_solves")}
               for k, m in entry["methods"].items()}
    return {"wall": wall, "methods": methods, "truth_metrics": entry.get("truth_metrics_s")}


def show(name: str, result: dict) -> None:
    truth = result.get("truth_metrics")
    once = "" if truth is None else f" (of which the truth's returns, once per run: {truth:.2f} s)"
    print(f"{name}: whole run {result['wall']:.1f} s{once}")
    print(f"  {'method':8s} {'total s':>8s} {'metrics s':>10s} {'share':>6s} {'nEVD':>8s} {'post. EVD':>10s}")
    for k, m in result["methods"].items():
        share = m["metrics"] / (m["total"] + m["metrics"])
        print(f"  {k:8s} {m['total']:8.2f} {m['metrics']:10.2f} {share:6.1%} {m['nevd']:8.4f} {m['evd_posterior']:10.4f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "sepsis-synthetic.yaml"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reference", help="a checkout whose code gives the reference figures")
    p.add_argument("--methods", nargs="+", default=ISSUE25_METHODS, help="the config's methods keys to run")
    p.add_argument("--repeats", type=int, default=1, help="alternate the two sides this many times")
    p.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # the reference's child process
    args = p.parse_args()
    args.config = str(Path(args.config).resolve())
    if args.repeats < 1:
        p.error(f"--repeats: got {args.repeats}, expected at least 1")
    if args.json:
        print(json.dumps(run(args.config, args.seed, args.methods)))
        return
    def child(where: str) -> dict:
        """One run in a fresh process with the code of ``where``: both sides start alike (the
        parent's own process ran about 15 % slower than a fresh one, on every method)."""
        env = {**os.environ, "PYTHONPATH": str(Path(where).resolve())}
        out = subprocess.run([sys.executable, str(Path(where) / "scripts" / Path(__file__).name), "--config",
                              args.config, "--seed", str(args.seed), "--json", "--methods", *args.methods],
                             env=env, check=True, capture_output=True, text=True, cwd=where).stdout
        return json.loads(out.strip().splitlines()[-1])
    for repeat in range(args.repeats):
        tag = f" [{repeat + 1}/{args.repeats}]" if args.repeats > 1 else ""
        if args.reference:
            reference = child(args.reference)
            show(f"reference ({args.reference}){tag}", reference)
        current = child(str(ROOT))
        show(f"this checkout{tag}", current)
        if args.reference:
            print(f"whole run: {reference['wall'] / current['wall']:.2f}x faster")


if __name__ == "__main__":
    main()
