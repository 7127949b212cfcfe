"""KD-BIRL at scale: the issue's targets, measured side by side in one run.

Feature reward (``rbf``, D = 4 bumps of width 0.25, ``w* = [1, -1, 0.5, -0.5]``),
n = 30 expert pairs, single-threaded, fixed seeds. Printed:

1. KD-BIRL inference against S at FIXED m and n (K = 158, m = 2000): the
   median time of one likelihood value-and-gradient and the study's sampler
   (tempered SMC, 1000 particles, random-walk moves); target: within 2x from
   the smallest to the largest l.
2. Training-set time against S * K (K = 158, m = 2000); target: the time per
   state and reward does not grow with l.
3. One harness run at ``--crossover-size`` (default 64) of KD-BIRL and BIRL
   with the settings of ``configs/scale-features.yaml`` (KD-BIRL: the sizing
   rule's K and m), each in a fresh subprocess: wall time
   split (training data, fit, inference, metrics), nEVD, and the peak resident
   memory of the process, and the posterior-EVD samples the config's adaptive
   estimate used; targets: metrics <= 10 % of the run, KD-BIRL total
   <= 0.1 x BIRL's at equal or better nEVD.
4. Peak resident memory of one harness run per method at ``--memory-size``
   (default 128, S = 16384), each in a fresh subprocess (``ru_maxrss``);
   target: 4 GB. BIRL and AVRIL run shortened chains there
   (``--memory-steps``): their memory does not grow with the chain length
   (a few parameters per sample), their time does.

    python scripts/bench_scale.py                          # l = 8 .. 128
    python scripts/bench_scale.py --sizes 8 16 --crossover-size 16 --memory-size 0
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads its BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from kdbirl.threads import use_single_thread  # noqa: E402

TRUE_W = [1.0, -1.0, 0.5, -0.5]
FEATURES = {"kind": "rbf", "count": 4, "width": 0.25}
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "scale-features.yaml"
"""The crossover run's settings (part 3) come from the study's config."""


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64, 128], help="grid sides l")
    p.add_argument("--crossover-size", type=int, default=64, help="l of the KD-BIRL vs BIRL run (0: skip)")
    p.add_argument("--memory-size", type=int, default=128, help="l of the peak-memory runs (0: skip)")
    p.add_argument("--memory-steps", type=int, default=200,
                   help="BIRL's samples (and warm-up) and AVRIL's updates in the peak-memory runs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run-one", nargs=2, metavar=("METHOD", "SIZE"), help=argparse.SUPPRESS)
    p.add_argument("--settings", default="{}", help=argparse.SUPPRESS)
    return p.parse_args()


def _problem(size: int, seed: int):
    from kdbirl.demos import expert_demonstrations
    from kdbirl.envs import gridworld_model
    from kdbirl.rewards import FeatureSpec, make_reward_family

    model = gridworld_model(size)
    family = make_reward_family("features", model, features=FeatureSpec(**FEATURES))
    reward = family.rewards(torch.tensor(TRUE_W, dtype=torch.float64))
    return model, family, expert_demonstrations(model, reward, 30, horizon=2 * size, seed=seed)


def inference_and_training(sizes: list[int], seed: int) -> None:
    from kdbirl.demos import encode_pairs
    from kdbirl.pipeline import KDBIRL

    print("1-2. KD-BIRL at fixed K = 158, m = 2000, n = 30")
    print(f"{'l':>4} {'S':>6} {'grad ms':>8} {'SMC s':>7} {'stages':>6} {'train s':>8} {'train ns/(S K)':>15}")
    rows = []
    for size in sizes:
        model, family, expert = _problem(size, seed)
        kd = KDBIRL(model, family, training_rewards=158, training_pairs=2000, horizon=2 * size,
                    inference="smc", smc_kernel="rwm", num_samples=1000)
        t0 = time.perf_counter()
        lik = kd.fit_likelihood(seed=seed, show_progress=False)  # the training set, then the CKDE
        train_s = time.perf_counter() - t0
        lik.set_expert(encode_pairs(model, expert.states, expert.actions, "coords_move"))
        theta = torch.tensor([0.5, -0.5, 0.2, -0.1], dtype=torch.float64, requires_grad=True)
        for _ in range(50):  # warm-up, not timed: the first size's first calls pay one-off set-up costs
            torch.autograd.grad(lik(None, theta), theta)
        times = []
        for _ in range(200):
            t = time.perf_counter()
            torch.autograd.grad(lik(None, theta), theta)
            times.append(time.perf_counter() - t)
        kd.likelihood = lik
        post = kd.fit(expert, seed=seed, show_progress=False)
        stages = post.diagnostics.get("num_stages", float("nan"))
        rows.append((size, statistics.median(times), post.timings["sample"], train_s / (size * size * 158)))
        print(f"{size:>4} {size * size:>6} {1e3 * rows[-1][1]:>8.3f} {rows[-1][2]:>7.2f} {stages:>6} "
              f"{train_s:>8.2f} {1e9 * rows[-1][3]:>15.1f}", flush=True)
    if len(rows) >= 2:
        g = [r[1] for r in rows]
        n = [r[2] for r in rows]
        tr = [r[3] for r in rows]
        print(f"   gradient time max/min {max(g) / min(g):.2f}; SMC inference time max/min {max(n) / min(n):.2f} "
              "(target <= 2; SMC's tempering steps vary with the posterior's shape)")
        print(f"   training time per state and reward, largest l / smallest l: {tr[-1] / tr[0]:.2f} "
              "(target <= 1: no faster than S * K); each l / smallest: "
              + ", ".join(f"l = {r[0]}: {r[3] / tr[0]:.2f}" for r in rows))


def run_one(method: str, size: int, seed: int, settings: dict | None = None) -> dict:
    """One harness run of one method of ``configs/scale-features.yaml`` at grid side ``size``
    (``settings`` override the method's)."""
    from kdbirl import harness
    from kdbirl.config import load_config, parse_config

    data = load_config(CONFIG).model_dump()
    data.update(seeds=[seed], sweep=None, show_progress=False,
                methods={method: {**data["methods"][method], **(settings or {})}})
    data["env"]["size"] = size
    cfg = parse_config(data)
    t0 = time.perf_counter()
    rec = harness.run_one(cfg, seed, show_progress=False)["methods"][method]
    wall = time.perf_counter() - t0
    return {"wall": wall, "runtime": rec["runtime_s"], "nevd": rec["metrics"]["nevd"],
            "evd_samples": rec["metrics"].get("evd_posterior_samples", data["metrics"]["posterior_evd_samples"]),
            "training_pairs": rec["diagnostics"].get("training_pairs"),
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _subprocess_run(method: str, size: int, seed: int, settings: dict | None = None) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--run-one", method, str(size), "--seed", str(seed),
                           "--settings", json.dumps(settings or {})], capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def crossover(size: int, seed: int) -> None:
    print(f"3. one harness run at l = {size} (S = {size * size}), seed {seed}, each method in its own process")
    out = {method: _subprocess_run(method, size, seed) for method in ("kdbirl", "birl")}
    print(f"{'method':>7} {'data s':>7} {'fit s':>6} {'infer s':>8} {'metrics s':>9} {'total s':>8} {'metrics %':>9} "
          f"{'nEVD':>6} {'EVD samples':>11} {'peak MB':>8}")
    for method, r in out.items():
        t = r["runtime"]
        share = 100 * t["metrics"] / (t["total"] + t["metrics"])
        print(f"{method:>7} {t['data']:>7.2f} {t['fit']:>6.2f} {t['sample']:>8.2f} {t['metrics']:>9.2f} "
              f"{t['total']:>8.2f} {share:>9.1f} {r['nevd']:>6.3f} {r['evd_samples']:>11.0f} {r['rss_mb']:>8.0f}")
    spent = [(r["runtime"]["total"], r["runtime"]["metrics"]) for r in out.values()]
    print(f"   metrics' share of the two runs together: {100 * sum(m for _, m in spent) / sum(a + m for a, m in spent):.1f} % "
          "(target <= 10 %)")
    kd, birl = out["kdbirl"], out["birl"]
    ratio = kd["runtime"]["total"] / birl["runtime"]["total"]
    verdict = "equal or better" if kd["nevd"] <= birl["nevd"] + 1e-9 else "worse"
    print(f"   KD-BIRL total / BIRL total = {ratio:.3f} (target <= 0.1) at {verdict} nEVD "
          f"({kd['nevd']:.3f} vs {birl['nevd']:.3f}); KD-BIRL m = {kd['training_pairs']}")


def memory(size: int, seed: int, steps: int) -> None:
    print(f"4. peak resident memory of one harness run at l = {size} (S = {size * size}), seed {seed}, "
          f"each method in its own process (BIRL {steps} + {steps} steps, AVRIL {steps} updates)")
    shortened = {"birl": {"num_samples": steps, "warmup_steps": steps}, "avril": {"steps": steps}}
    print(f"{'method':>7} {'data s':>7} {'fit s':>7} {'infer s':>8} {'metrics s':>9} {'total s':>8} {'nEVD':>6} "
          f"{'peak MB':>8}")
    for method in ("kdbirl", "birl", "avril"):
        r = _subprocess_run(method, size, seed, shortened.get(method))
        t = r["runtime"]
        print(f"{method:>7} {t['data']:>7.2f} {t['fit']:>7.2f} {t['sample']:>8.2f} {t['metrics']:>9.2f} "
              f"{t['total']:>8.2f} {r['nevd']:>6.3f} {r['rss_mb']:>8.0f}  "
              f"({'within' if r['rss_mb'] <= 4096 else 'OVER'} 4 GB)", flush=True)


def main() -> None:
    args = parse_args()
    use_single_thread()
    if args.run_one:
        print(json.dumps(run_one(args.run_one[0], int(args.run_one[1]), args.seed, json.loads(args.settings))))
        return
    print(f"torch {torch.__version__}, 1 thread; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    inference_and_training(args.sizes, args.seed)
    if args.crossover_size:
        crossover(args.crossover_size, args.seed)
    if args.memory_size:
        memory(args.memory_size, args.seed, args.memory_steps)


if __name__ == "__main__":
    main()
