"""KD-BIRL's fixed costs (issue 12): reuse across sweep values and a cheaper calibration, measured
side by side with a reference in one run.

Printed:

1. ``kernel``: the tempering calibration's state kernel (its ``J n`` simulated pairs
   against every training pair, most of a calibration at large ``S``) at each ``--sizes``
   l with the feature reward of ``configs/scale-features.yaml``: the reference (the
   previous row-major layout in 64 MiB chunks with torch's ``exp``, written out below)
   against :meth:`CKDELikelihood._state_log_kernel`; the best of ``--repeats`` each,
   alternating, and the largest difference between the two.
2. ``calibration``: :func:`calibrate_tempering` whole, with the reference kernel
   patched into the likelihood against the library's; the two ``tau`` must be equal.
3. ``sweep``: ``run_experiment`` with ``reuse=False`` (every run draws its own training
   set) against ``reuse=True`` (:mod:`kdbirl.reuse`), serial, on a gridworld sweep over
   ``demos.expert_pairs`` (``kdbirl`` and ``kdbirl@paper``) and on ``configs/mountaincar.yaml``
   shortened (``--mc-values`` trajectories, one seed, KD-BIRL only); the results must be
   equal (``harness.comparable_results``). Best of ``--repeats`` alternating legs; each leg
   starts from an empty memo (the runs of ``reuse=True`` store what they build, and the
   next leg's first run of a seed must build it again).

    python scripts/bench_kdcost.py                     # all parts, l = 32 and 64
    python scripts/bench_kdcost.py --only sweep
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads its BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from kdbirl.threads import use_single_thread  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", choices=["kernel", "calibration", "sweep"],
                   default=["kernel", "calibration", "sweep"])
    p.add_argument("--sizes", type=int, nargs="+", default=[32, 64], help="grid sides l (parts 1-2)")
    p.add_argument("--repeats", type=int, default=2, help="alternating repetitions of each comparison")
    p.add_argument("--mc-values", type=int, nargs="+", default=[1, 3, 7], help="MountainCar sweep values")
    p.add_argument("--grid-size", type=int, default=32, help="l of the gridworld sweep")
    return p.parse_args()


def reference_state_log_kernel(lik, expert_unique: torch.Tensor) -> torch.Tensor:
    """The state kernel as the library computed it before this benchmark's change, written out:
    one row-major block of ``ceil(P / K)`` slots per reward (a reward with more combinations over
    several blocks), 64 MiB chunks of expert rows, torch's ``exp`` (Euclidean state metric)."""
    train = lik.train_unique_inputs.double()
    center = train.mean(0)
    xs, train = expert_unique.double() - center, train - center
    counts = lik.pair_counts.double()
    reward_of, input_of = lik.pair_reward_index, lik.pair_input_index
    P, K = reward_of.shape[0], lik.num_training_rewards
    slots = -(-P // K)
    order = torch.argsort(reward_of, stable=True)
    per_reward = torch.bincount(reward_of, minlength=K)
    blocks_of = -(-per_reward // slots)
    rank = torch.arange(P) - (torch.cumsum(per_reward, 0) - per_reward)[reward_of[order]]
    block = (torch.cumsum(blocks_of, 0) - blocks_of)[reward_of[order]] + rank // slots
    n_blocks = int(blocks_of.sum())
    pad_input = torch.zeros(n_blocks, slots, dtype=torch.long)
    pad_input[block, rank % slots] = input_of[order]
    pad_log_count = torch.full((n_blocks, slots), -math.inf, dtype=torch.float64)
    pad_log_count[block, rank % slots] = counts.log()[order]
    block_reward = torch.repeat_interleave(torch.arange(K), blocks_of)
    flat_input, flat_log_count = pad_input.reshape(-1), pad_log_count.reshape(-1)
    n_u, U = xs.shape[0], train.shape[0]
    out = torch.empty(n_u + 1, K, dtype=torch.float64)
    rows = max(1, min(n_u, min(lik.memory_budget_bytes, 64 * 2**20) // 8 // (U + 2 * flat_input.shape[0])))
    coef = -0.5 / lik.state_bandwidth
    for r0 in range(0, n_u, rows):
        x = xs[r0:r0 + rows]
        log_state = torch.addmm((coef * train.square().sum(1))[None], x, train.T, alpha=-2.0 * coef)
        blocks = log_state[:, flat_input].add_(flat_log_count).view(-1, *pad_input.shape)
        top = blocks.amax(-1, keepdim=True)
        G = blocks.sub_(top).exp_().sum(-1).log_().add_(top[..., 0])  # [r, K_b]
        if n_blocks != K:  # a logsumexp over each reward's blocks
            index = block_reward.expand(G.shape[0], -1)
            seg_max = G.new_full((G.shape[0], K), -math.inf).scatter_reduce_(1, index, G, "amax")
            G = G.new_zeros(G.shape[0], K).scatter_add_(1, index, (G - seg_max.gather(1, index)).exp()).log_() + seg_max
        out[r0:r0 + G.shape[0]] = G.add_(coef * x.square().sum(1, keepdim=True))
    out[n_u] = torch.zeros(K, dtype=torch.float64).index_add_(0, reward_of, counts).log_()
    return out


def calibration_problem(size: int):
    """The l = ``size`` feature problem of the crossover study: its fitted KD-BIRL and the
    calibration's distinct simulated pairs (as :func:`calibrate_tempering` draws them)."""
    from kdbirl import harness
    from kdbirl.config import load_config
    from kdbirl.demos import encode_pairs
    from kdbirl.likelihood.tempering import simulate_experts
    from kdbirl.pipeline import KDBIRL

    cfg = load_config(ROOT / "configs" / "scale-features.yaml").with_sweep_value(size)
    inputs = harness.run_inputs(cfg, 0)
    kd = KDBIRL(inputs.model, inputs.family, horizon=inputs.horizon, inference="smc")
    kd.fit_likelihood(seed=0, show_progress=False)
    gen = torch.Generator().manual_seed(0)
    truths = inputs.family.sample_prior(kd.settings.calibration_sims, generator=gen)
    pairs, _ = simulate_experts(inputs.model, inputs.family.rewards(truths), len(inputs.expert),
                                horizon=inputs.horizon, agent="optimal", alpha=1.0, generator=gen)
    x = torch.unique(encode_pairs(inputs.model, pairs.states, pairs.actions, "coords_move"), dim=0)
    return kd, inputs, x


def alternating(reference, library, repeats: int) -> tuple[list[float], list[object]]:
    """Best seconds and last values of ``reference()`` and ``library()``, called in turn ``repeats``
    times so that the machine's load hits both alike."""
    best, values = [math.inf, math.inf], [None, None]
    for _ in range(repeats):
        for i, fn in enumerate((reference, library)):
            t0 = time.perf_counter()
            values[i] = fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best, values


def part_kernel(args: argparse.Namespace) -> None:
    print("\n1. calibration state kernel: reference (row-major, 64 MiB chunks, torch exp) vs library")
    print(f"{'l':>4} {'rows':>6} {'U':>6} {'P':>7} {'reference s':>12} {'library s':>10} {'ratio':>6} {'max rel diff':>13}")
    for size in args.sizes:
        kd, _, x = calibration_problem(size)
        lik = kd.likelihood
        (t_ref, t_new), (G_ref, G_new) = alternating(lambda: reference_state_log_kernel(lik, x),
                                                     lambda: lik._state_log_kernel(x), args.repeats)
        diff = float(((G_new - G_ref).abs() / G_ref.abs().clamp_min(1.0)).max())
        print(f"{size:>4} {x.shape[0]:>6} {lik.train_unique_inputs.shape[0]:>6} {lik.pair_counts.shape[0]:>7} "
              f"{t_ref:>12.2f} {t_new:>10.2f} {t_ref / t_new:>6.2f} {diff:>13.1e}")


def part_calibration(args: argparse.Namespace) -> None:
    from kdbirl.likelihood.tempering import calibrate_tempering

    print("\n2. calibrate_tempering whole: reference kernel vs library (same tau required)")
    print(f"{'l':>4} {'reference s':>12} {'library s':>10} {'ratio':>6} {'tau ref':>9} {'tau lib':>9} {'equal':>6}")
    for size in args.sizes:
        kd, inputs, _ = calibration_problem(size)
        lik = kd.likelihood
        options = dict(expert_pairs=len(inputs.expert), horizon=inputs.horizon, seed=0)

        def library():
            return calibrate_tempering(lik, inputs.model, inputs.family, **options)

        def reference():
            lik._state_log_kernel = lambda x: reference_state_log_kernel(lik, x)  # this instance only
            try:
                return library()
            finally:
                del lik._state_log_kernel

        (t_ref, t_new), (ref, new) = alternating(reference, library, args.repeats)
        print(f"{size:>4} {t_ref:>12.2f} {t_new:>10.2f} {t_ref / t_new:>6.2f} {ref.tau:>9.4g} {new.tau:>9.4g} "
              f"{str(ref.tau == new.tau):>6}")


def part_sweep(args: argparse.Namespace) -> None:
    from kdbirl.config import ExperimentConfig, load_config
    from kdbirl.harness import comparable_results, load_results, run_experiment
    from kdbirl.reuse import SHARED

    grid = ExperimentConfig(**{
        "name": "bench-reuse-grid", "seeds": [0, 1],
        "env": {"size": args.grid_size, "slip": 0.0, "gamma": 0.9},
        "reward": {"family": "features", "features": {"kind": "rbf", "count": 4, "width": 0.25},
                   "true": [1.0, -1.0, 0.5, -0.5]},
        "demos": {"expert_pairs": 30, "agent": "optimal"},
        "sweep": {"key": "demos.expert_pairs", "values": [10, 30, 60]},
        "methods": {"kdbirl": {"inference": "smc", "num_samples": 1000},
                    "kdbirl@paper": {"inference": "smc", "num_samples": 1000, "calibration": "none"}},
        "metrics": {"posterior_evd_samples": 20}, "show_progress": False})
    mc = load_config(ROOT / "configs" / "mountaincar.yaml").model_dump()
    mc.update(name="bench-reuse-mountaincar", seeds=[0], sweep={"key": "demos.expert_trajectories",
                                                                "values": args.mc_values},
              methods={"kdbirl": mc["methods"]["kdbirl"]}, show_progress=False)
    print("\n3. a sweep that leaves KD-BIRL's training set unchanged: reuse=False vs reuse=True (serial)")
    print(f"{'config':>26} {'runs':>5} {'no reuse s':>11} {'reuse s':>8} {'ratio':>6} {'data s saved':>13} {'equal':>6}")
    for cfg in (grid, ExperimentConfig(**mc)):
        def leg(reuse: bool):
            SHARED.clear()  # each leg's first run of a seed builds its set
            out = tempfile.mkdtemp(prefix="bench-kdcost-")
            run_experiment(cfg, out, reuse=reuse)
            return load_results(out)

        (wall_off, wall_on), (off, on) = alternating(lambda: leg(False), lambda: leg(True), args.repeats)
        walls, results = {False: wall_off, True: wall_on}, {False: off, True: on}
        saved = sum(rec["runtime_s"].get("data_reused", 0.0) + rec["runtime_s"].get("fit_reused", 0.0)
                    for run in results[True]["runs"] for rec in run["methods"].values())
        equal = comparable_results(results[False]["runs"]) == comparable_results(results[True]["runs"])
        print(f"{cfg.name:>26} {len(results[True]['runs']):>5} {walls[False]:>11.1f} {walls[True]:>8.1f} "
              f"{walls[False] / walls[True]:>6.2f} {saved:>13.1f} {str(equal):>6}")


def main() -> None:
    args = parse_args()
    use_single_thread()
    print(f"torch {torch.__version__}, load average {os.getloadavg()[0]:.1f} (2 cores)")
    if "kernel" in args.only:
        part_kernel(args)
    if "calibration" in args.only:
        part_calibration(args)
    if "sweep" in args.only:
        part_sweep(args)
    print(json.dumps({"load_average_end": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
