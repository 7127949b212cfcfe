"""KD-BIRL's calibrated default against BIRL at l = 64 (issue 25 item 2), with the reference code beside it.

The problem is ``configs/scale-features-64.yaml`` (64 x 64 grid, 4 RBF features, n = 30, 3 seeds)
with only its ``kdbirl`` (the calibrated default, SMC) and ``birl`` (the tuned defaults) methods,
one seed at a time through :func:`kdbirl.harness.run_one`, serial. For each seed, first the
reference (``--reference DIR``: the same run of KD-BIRL alone with the code of another checkout,
``PYTHONPATH=DIR``, in a fresh process), then this checkout's KD-BIRL and BIRL, so that the three
meet the machine in the same state. Printed per seed: KD-BIRL's data / fit / sample / total and
metric seconds, nEVD and ``tau``, the same for the reference, BIRL's total, metrics and nEVD; then
the sums and the ratio KD-BIRL / BIRL of the summed totals, without and with each side's metrics
(the target is 0.12x), and the reference's ratio against the same BIRL runs.

    python scripts/bench_calib64.py --reference /work/main
    python scripts/bench_calib64.py --seeds 0 1 2 --reference /work/main --variants

``--variants`` adds both ``calibration_truths`` protocols as two more methods of the same runs
(``kdbirl@prior``, ``kdbirl@training``); they share the default's training set through
:mod:`kdbirl.reuse`, which the figures charge back to each (``data_reused``, ``fit_reused``).
``--method LABEL=JSON`` (repeatable) adds KD-BIRL with those settings changed as ``kdbirl@LABEL``,
e.g. issue 27's two-round candidate::

    python scripts/bench_calib64.py --method 'cr2r99={"likelihood": "conditional", "rounds": 2,
        "second_round_calibration": "region", "truncation_mass": 0.99}'

``--likelihood conditional`` runs KD-BIRL (and the reference's, and the variants) with the
state-conditional CKDE instead of the joint (issue 27):

    python scripts/bench_calib64.py --likelihood conditional --reference /work/main
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads its BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "scale-features-64.yaml"


def run(config: str, seed: int, methods: list[str], likelihood: str = "joint",
        variants: dict[str, dict] | None = None) -> dict:
    """One seed of ``config`` with only ``methods`` (KD-BIRL's with ``likelihood``), plus ``variants``
    (``{key: settings}``: KD-BIRL's settings updated by these, as more methods of the same run): each
    method's seconds, nEVD and ``tau``."""
    from kdbirl.threads import use_single_thread

    use_single_thread()
    from kdbirl.config import ExperimentConfig, load_config
    from kdbirl.harness import run_one

    cfg = load_config(config)
    cfg = cfg.with_sweep_value(cfg.sweep.values[0]) if cfg.sweep is not None else cfg
    data = cfg.model_dump()
    data["methods"] = {k: v for k, v in data["methods"].items() if k in methods}
    if likelihood != "joint" and "kdbirl" in data["methods"]:
        data["methods"]["kdbirl"] = {**data["methods"]["kdbirl"], "likelihood": likelihood}
    data["methods"].update({k: {**data["methods"].get("kdbirl", {}), **v} for k, v in (variants or {}).items()})
    data["sweep"] = None
    entry = run_one(ExperimentConfig(**data), seed, show_progress=False)
    out = {}
    for key, m in entry["methods"].items():
        t = m["runtime_s"]
        reused = t.get("data_reused", 0.0) + t.get("fit_reused", 0.0)  # kdbirl.reuse: charged back
        out[key] = {"data": t.get("data", 0.0) + t.get("data_reused", 0.0), "fit": t.get("fit", 0.0) + t.get("fit_reused", 0.0),
                    "sample": t.get("sample", 0.0), "total": t["total"] + reused, "metrics": t["metrics"],
                    "nevd": m["metrics"]["nevd"], "tau": m["diagnostics"].get("tau")}
    return out


def reference_run(reference: str, config: str, seed: int, likelihood: str = "joint") -> dict:
    env = {**os.environ, "PYTHONPATH": str(Path(reference).resolve())}
    out = subprocess.run([sys.executable, __file__, "--config", config, "--seeds", str(seed), "--child",
                          "--likelihood", likelihood],
                         env=env, check=True, capture_output=True, text=True, cwd=reference).stdout
    return json.loads(out.strip().splitlines()[-1])["kdbirl"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(CONFIG))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--reference", help="a checkout whose KD-BIRL gives the reference figures")
    p.add_argument("--variants", action="store_true",
                   help="also both calibration_truths protocols (kdbirl@prior, kdbirl@training; their shared "
                        "training set charged to each)")
    p.add_argument("--likelihood", choices=["joint", "conditional"], default="joint",
                   help="KD-BIRL's CKDE: the joint density (default) or the state-conditional one")
    p.add_argument("--method", action="append", default=[], metavar="LABEL=JSON",
                   help="also KD-BIRL with these settings changed, as kdbirl@LABEL in the same runs, e.g. "
                        "'cr2r99={\"likelihood\": \"conditional\", \"rounds\": 2}' (repeatable)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)  # the reference's process
    args = p.parse_args()
    args.config = str(Path(args.config).resolve())
    if args.child:
        print(json.dumps(run(args.config, args.seeds[0], ["kdbirl"], args.likelihood)))
        return
    print(f"load average {os.getloadavg()[0]:.1f} (2 cores); KD-BIRL's likelihood: {args.likelihood}")
    head = (f"{'seed':>4} {'who':>9} {'data s':>7} {'fit s':>7} {'sample s':>8} {'total s':>8} {'metrics s':>9} "
            f"{'nEVD':>7} {'tau':>8}")
    print(head)
    variants = {"kdbirl@prior": {"calibration_truths": "prior"},  # the calibration's two truth protocols
                "kdbirl@training": {"calibration_truths": "training"}} if args.variants else {}
    for spec in args.method:
        label, _, text = spec.partition("=")
        try:
            settings = json.loads(text)
        except json.JSONDecodeError:
            settings = None
        if not label or not isinstance(settings, dict):
            p.error(f"--method: got {spec!r}, expected LABEL={{JSON object of KD-BIRL settings}}")
        variants[f"kdbirl@{label}"] = settings
    extra = list(variants)
    sums = {"ref": [0.0, 0.0], "kd": [0.0, 0.0], "birl": [0.0, 0.0], **{key: [0.0, 0.0] for key in extra}}

    def row(seed: int, who: str, m: dict) -> None:
        tau = "" if m.get("tau") is None else f"{m['tau']:.4g}"
        print(f"{seed:>4} {who:>9} {m['data']:>7.2f} {m['fit']:>7.2f} {m['sample']:>8.2f} {m['total']:>8.2f} "
              f"{m['metrics']:>9.2f} {m['nevd']:>7.3f} {tau:>8}")

    for seed in args.seeds:
        if args.reference:
            ref = reference_run(args.reference, args.config, seed, args.likelihood)
            row(seed, "reference", ref)
            sums["ref"][0] += ref["total"]
            sums["ref"][1] += ref["metrics"]
        current = run(args.config, seed, ["kdbirl", "birl"], args.likelihood, variants)
        row(seed, "kdbirl", current["kdbirl"])
        for key in extra:
            row(seed, key.split("@")[1], current[key])
            sums[key][0] += current[key]["total"]
            sums[key][1] += current[key]["metrics"]
        row(seed, "birl", current["birl"])
        for key, name in (("kd", "kdbirl"), ("birl", "birl")):
            sums[key][0] += current[name]["total"]
            sums[key][1] += current[name]["metrics"]
    (kd, kd_m), (birl, birl_m) = sums["kd"], sums["birl"]
    print(f"sums: kdbirl {kd:.2f} s (+ metrics {kd_m:.2f}), birl {birl:.2f} s (+ metrics {birl_m:.2f})")
    print(f"ratio kdbirl / birl: {kd / birl:.3f}x without metrics, {(kd + kd_m) / (birl + birl_m):.3f}x with them "
          "(target 0.12x)")
    for key in extra:
        t, t_m = sums[key]
        print(f"{key}: {t:.2f} s (+ metrics {t_m:.2f}): {t / birl:.3f}x / {(t + t_m) / (birl + birl_m):.3f}x")
    if args.reference:
        ref, ref_m = sums["ref"]
        print(f"reference kdbirl {ref:.2f} s (+ metrics {ref_m:.2f}): {ref / birl:.3f}x / "
              f"{(ref + ref_m) / (birl + birl_m):.3f}x of the same birl runs; this checkout {ref / kd:.2f}x faster")
    print(json.dumps({"load_average_end": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
