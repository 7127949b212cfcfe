"""KD-BIRL's accuracy with the joint and the state-conditional CKDE on one long trajectory (issue 27).

The problem of issue 27: a ``size x size`` grid (default 32), the linear reward with
``beta = [0.5, 1]`` (or ``--truths prior``: one truth per seed drawn from the prior box), ``n = 30``
optimal pairs from one trajectory of horizon 64, one expert seed per row, the same seeds for every
variant. Each variant is the default KD-BIRL (tempered SMC, the sizing rule's ``K`` and ``m``, a
training set drawn from the seed) with one setting changed; printed per variant: mean nEVD of
the posterior-mean reward, how many seeds are above 0.01, the 90 % interval's coverage of the
truth's direction, and seconds per seed. With ``--exact`` the exact posterior of the expert model
on a 101^2 grid (:mod:`kdbirl.metrics.reference`) is a row too.

Usage::

    PYTHONPATH=$PWD python scripts/bench_conditional.py --size 32 --seeds 20
    PYTHONPATH=$PWD python scripts/bench_conditional.py --variants joint,conditional --truths prior
    PYTHONPATH=$PWD python scripts/bench_conditional.py --variants joint,joint-rounds2 --seeds 3 --fresh
    PYTHONPATH=$PWD python scripts/bench_conditional.py --truths prior --seeds 40 --exact --json p.json --figure p.png

With ``--exact`` the table also gives each variant's nEVD less the exact posterior's, seed by seed
(issue 27's yardstick), and ``--figure`` plots one against the other; ``--from-json`` redoes the
table and figure of a saved ``--json`` without fitting.

Under :func:`kdbirl.reuse.reusing` (the default) a later variant reuses the first's training set and
any calibration it shares, so its seconds leave those out; ``--fresh`` times whole fits.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
from pathlib import Path

import torch

from kdbirl.threads import use_single_thread

VARIANTS = {
    "joint": {"likelihood": "joint"},
    "conditional": {"likelihood": "conditional"},
    "conditional-once": {"likelihood": "conditional", "repeats": "once"},
    "joint-h0.003": {"likelihood": "joint", "reward_bandwidth": 0.003},
    "conditional-h0.003": {"likelihood": "conditional", "reward_bandwidth": 0.003},
    # issue 27 item 3: a second round of K training rewards in the first posterior's 0.999 HPD region
    "joint-rounds2": {"likelihood": "joint", "rounds": 2},
    "joint-rounds2-keep": {"likelihood": "joint", "rounds": 2, "second_round_bandwidth": "keep"},
    "joint-rounds2-h0.003": {"likelihood": "joint", "rounds": 2, "reward_bandwidth": 0.003},
    "joint-rounds2-K300": {"likelihood": "joint", "rounds": 2, "second_round_rewards": 300},
    "joint-rounds2-m0.99": {"likelihood": "joint", "rounds": 2, "truncation_mass": 0.99},
    "conditional-rounds2": {"likelihood": "conditional", "rounds": 2},
    "joint-rounds2-region": {"likelihood": "joint", "rounds": 2, "second_round_calibration": "region"},
    "conditional-rounds2-region": {"likelihood": "conditional", "rounds": 2, "second_round_calibration": "region"},
    "conditional-rounds2-region-m0.99": {"likelihood": "conditional", "rounds": 2,
                                         "second_round_calibration": "region", "truncation_mass": 0.99},
    "conditional-rounds2-region-m0.9999": {"likelihood": "conditional", "rounds": 2,
                                           "second_round_calibration": "region", "truncation_mass": 0.9999},
}


def direction_interval_covers(theta: torch.Tensor, weights: torch.Tensor | None, truth: torch.Tensor,
                              level: float = 0.9) -> bool:
    """Whether the central ``level`` interval of the posterior's direction ``atan2(b2, b1)`` holds the truth's,
    the angles unwrapped around the posterior's circular mean."""
    w = torch.full((theta.shape[0],), 1.0 / theta.shape[0], dtype=torch.float64) if weights is None \
        else weights.double() / weights.double().sum()
    ang = torch.atan2(theta[:, 1], theta[:, 0])
    centre = torch.atan2((w * ang.sin()).sum(), (w * ang.cos()).sum())
    rel = torch.remainder(ang - centre + math.pi, 2 * math.pi) - math.pi
    t = float(torch.remainder(torch.atan2(truth[1], truth[0]) - centre + math.pi, 2 * math.pi) - math.pi)
    order = torch.argsort(rel)
    cdf = torch.cumsum(w[order], 0)
    lo = float(rel[order][int(torch.searchsorted(cdf, torch.tensor((1 - level) / 2, dtype=torch.float64)))])
    hi_i = min(int(torch.searchsorted(cdf, torch.tensor((1 + level) / 2, dtype=torch.float64))), len(order) - 1)
    return lo <= t <= float(rel[order][hi_i])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--pairs", type=int, default=30)
    p.add_argument("--horizon", type=int, default=64)
    p.add_argument("--variants", default="joint,conditional")
    p.add_argument("--truths", choices=("fixed", "prior"), default="fixed",
                   help="fixed: beta = [0.5, 1]; prior: seed s's truth drawn from the prior box")
    p.add_argument("--exact", action="store_true", help="also the exact posterior on a 101^2 grid")
    p.add_argument("--json", default=None, help="write the per-seed figures here")
    p.add_argument("--figure", default=None,
                   help="with --exact: a PNG of each variant's nEVD per seed against the exact posterior's")
    p.add_argument("--from-json", default=None,
                   help="no fits: print the table (and --figure) of a --json file written before")
    p.add_argument("--fresh", action="store_true",
                   help="no training set or calibration shared between variants: each row's seconds are a whole fit's")
    args = p.parse_args()
    use_single_thread()
    if args.from_json:
        summarise(json.loads(open(args.from_json).read()), args)
        return

    from kdbirl import LinearReward, expert_demonstrations
    from kdbirl.envs import gridworld_model
    from kdbirl.metrics import normalized_evd
    from kdbirl.pipeline import KDBIRL
    from kdbirl.reuse import reusing

    model = gridworld_model(args.size)
    family = LinearReward(model)
    names = [v for v in args.variants.split(",") if v]
    rows: dict[str, list[dict]] = {v: [] for v in names + (["exact"] if args.exact else [])}
    print(f"{args.size}x{args.size}, n = {args.pairs}, horizon {args.horizon}, truths {args.truths}, "
          f"seeds {args.first_seed}..{args.first_seed + args.seeds - 1}", flush=True)
    print(f"{'seed':>4s} {'variant':>17s} {'nEVD':>8s} {'covers':>6s} {'tau':>7s} {'s':>6s}", flush=True)
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        if args.truths == "fixed":
            beta = torch.tensor([0.5, 1.0], dtype=torch.float64)
        else:
            beta = family.sample_prior(1, generator=torch.Generator().manual_seed(10_000 + seed))[0]
        truth = family.rewards(beta)
        expert = expert_demonstrations(model, truth, args.pairs, horizon=args.horizon, seed=seed)
        with (contextlib.nullcontext() if args.fresh else reusing()):  # one training set per seed, shared
            for name in names:
                t0 = time.perf_counter()
                kd = KDBIRL(model, family, horizon=args.horizon, **VARIANTS[name])
                post = kd.fit(expert, seed=seed, show_progress=False)
                nevd = float(normalized_evd(model, truth, post.mean_reward))
                covers = direction_interval_covers(post.param_samples, post.weights, beta)
                row = dict(seed=seed, nevd=nevd, covers=covers, tau=kd.tau, seconds=time.perf_counter() - t0,
                           K=kd.training_rewards, m=kd.training_pairs,
                           reward_bandwidth=post.diagnostics.get("reward_bandwidth"),
                           region_share=post.diagnostics.get("truncation_prior_share"))
                rows[name].append(row)
                print(f"{seed:4d} {name:>17s} {nevd:8.4f} {str(covers):>6s} {kd.tau:7.4f} {row['seconds']:6.1f}",
                      flush=True)
        if args.exact:
            from kdbirl.metrics.reference import reference_posterior

            t0 = time.perf_counter()
            ref = reference_posterior(model, family, expert)
            nevd = float(normalized_evd(model, truth, ref.mean_reward))
            covers = direction_interval_covers(ref.param_samples, ref.weights, beta)
            rows["exact"].append(dict(seed=seed, nevd=nevd, covers=covers, tau=1.0, seconds=time.perf_counter() - t0))
            print(f"{seed:4d} {'exact':>17s} {nevd:8.4f} {str(covers):>6s} {'':>7s} {rows['exact'][-1]['seconds']:6.1f}",
                  flush=True)
    if args.json:
        from kdbirl.io import atomic_write_text

        atomic_write_text(args.json, json.dumps(rows, indent=1))
    summarise(rows, args)


def summarise(rows: dict[str, list[dict]], args: argparse.Namespace) -> None:
    """The table over seeds (with the gap to the exact posterior where it is a row), and ``--figure``."""
    print()
    exact = {r["seed"]: r["nevd"] for r in rows.get("exact", [])}
    gap_head = " mean nEVD - exact's | seeds > exact + 0.01 | seeds < exact - 0.01 |" if exact else ""
    print("| variant | seeds | mean nEVD | median nEVD | seeds with nEVD > 0.01 | 90 % direction interval covers |"
          f"{gap_head} s / seed |")
    print("|---|---|---|---|---|---|" + ("---|---|---|" if exact else "") + "---|")
    for name, rs in rows.items():
        if not rs:
            continue
        v = torch.tensor([r["nevd"] for r in rs])
        gap = ""
        if exact:  # the yardstick of issue 27 item 5: how far each seed's nEVD is from the exact posterior's
            g = v - torch.tensor([exact[r["seed"]] for r in rs])
            gap = f" {float(g.mean()):+.4f} | {int((g > 0.01).sum())} | {int((g < -0.01).sum())} |"
        print(f"| {name} | {len(rs)} | {float(v.mean()):.4f} | {float(v.median()):.4f} | {int((v > 0.01).sum())} / "
              f"{len(rs)} | {sum(r['covers'] for r in rs)} / {len(rs)} |{gap} "
              f"{sum(r['seconds'] for r in rs) / len(rs):.1f} |")
    if args.figure:
        plot_against_exact(rows, args.figure, title=f"{args.size}x{args.size}, {args.truths} truths")


def plot_against_exact(rows: dict[str, list[dict]], path: str, *, title: str) -> None:
    """Each variant's nEVD per seed against the exact posterior's (one panel per variant): points on the
    diagonal match the exact posterior, points above it are worse. Written atomically."""
    import matplotlib.pyplot as plt

    from kdbirl.report.figures import save_png  # the Agg backend, an atomic PNG

    exact = {r["seed"]: r["nevd"] for r in rows.get("exact", [])}
    names = [n for n in rows if n != "exact" and rows[n]]
    if not exact or not names:
        raise ValueError("figure: got no exact row or no variant, expected --exact and at least one variant")
    fig, axes = plt.subplots(1, len(names), figsize=(3.4 * len(names), 3.4), squeeze=False, sharey=True)
    top = max(max(r["nevd"] for r in rs) for rs in rows.values()) * 1.08 + 0.02
    for ax, name in zip(axes[0], names):
        x = [exact[r["seed"]] for r in rows[name]]
        y = [r["nevd"] for r in rows[name]]
        rng = torch.Generator().manual_seed(0)  # a little jitter: nEVD takes few values here
        jx = (torch.rand(len(x), generator=rng) - 0.5) * 0.02 * top
        jy = (torch.rand(len(y), generator=rng) - 0.5) * 0.02 * top
        ax.scatter([a + float(b) for a, b in zip(x, jx)], [a + float(b) for a, b in zip(y, jy)], s=14, alpha=0.7)
        ax.plot([0, top], [0, top], color="grey", lw=0.8)
        worse = sum(b > a + 0.01 for a, b in zip(x, y))
        better = sum(b < a - 0.01 for a, b in zip(x, y))
        ax.set_title(f"{name}\n{worse} worse, {better} better than exact", fontsize=8)
        ax.set_xlabel("exact posterior's nEVD")
        ax.set_xlim(-0.02, top)
        ax.set_ylim(-0.02, top)
    axes[0][0].set_ylabel("method's nEVD (posterior-mean reward)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    print(f"wrote {save_png(fig, Path(path))}")


if __name__ == "__main__":
    main()
