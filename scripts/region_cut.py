"""How much of the exact posterior the second round's region cuts (issue 27; ``docs/calibration.md``,
"The exact posterior as the yardstick", "What the region cuts").

The problem of ``scripts/bench_conditional.py`` (a ``size x size`` grid, the linear reward, ``n = 30``
optimal pairs from one trajectory of horizon 64; ``--truths fixed`` is ``beta = [0.5, 1]``, ``prior``
seed ``s``'s truth drawn with ``torch.Generator().manual_seed(10000 + s)``). Per seed it fits the
first round of the two-round conditional (``likelihood: conditional``, one round, the same seed), builds
its region at each ``--masses`` exactly as ``KDBIRL(rounds=2)`` does (the highest-density set of
``log prior + tau_1 log L_1`` holding that mass of the first posterior's points), and reports whether
the truth lies inside it, the exact posterior's mass inside it (:func:`kdbirl.metrics.reference.
reference_posterior` on a 101^2 grid) and the prior share it holds.

    PYTHONPATH=$PWD python scripts/region_cut.py --seeds 40 --truths fixed
    PYTHONPATH=$PWD python scripts/region_cut.py --seeds 40 --truths prior --masses 0.99 0.999 0.9999
"""
from __future__ import annotations

import argparse

from kdbirl.threads import use_single_thread


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--seeds", type=int, default=40)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--truths", choices=("fixed", "prior"), default="fixed")
    p.add_argument("--masses", type=float, nargs="+", default=[0.99, 0.999, 0.9999])
    args = p.parse_args()
    use_single_thread()
    import torch

    from kdbirl import LinearReward, expert_demonstrations
    from kdbirl.envs import gridworld_model
    from kdbirl.likelihood.truncation import hpd_threshold
    from kdbirl.metrics.reference import reference_posterior
    from kdbirl.pipeline import KDBIRL

    model = gridworld_model(args.size)
    family = LinearReward(model)
    table = {m: {"outside": [], "cut": [], "share": []} for m in args.masses}
    print(f"{'seed':>4s} " + " ".join(f"{'m=' + str(m) + ': truth in / exact in / share':>34s}" for m in args.masses))
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        if args.truths == "fixed":
            beta = torch.tensor([0.5, 1.0], dtype=torch.float64)
        else:
            beta = family.sample_prior(1, generator=torch.Generator().manual_seed(10_000 + seed))[0]
        expert = expert_demonstrations(model, family.rewards(beta), 30, horizon=64, seed=seed)
        kd = KDBIRL(model, family, horizon=64, likelihood="conditional")
        first = kd.fit(expert, seed=seed, show_progress=False)
        log_density = kd.log_posterior_density()  # the density whose level set is the region
        ref = reference_posterior(model, family, expert)
        at_grid, at_truth, at_first = log_density(ref.param_samples), float(log_density(beta[None])), \
            log_density(first.param_samples)
        cells = []
        for m in args.masses:
            threshold = hpd_threshold(at_first, first.weights, m)
            inside = at_grid >= threshold
            exact_in = float(ref.weights[inside].sum())
            share = float(inside.double().mean())  # the grid's points are uniform over the prior box
            if at_truth < threshold:
                table[m]["outside"].append(seed)
            if exact_in < 0.99:
                table[m]["cut"].append((seed, exact_in))
            table[m]["share"].append(share)
            cells.append(f"{str(at_truth >= threshold):>6s} / {exact_in:.3f} / {share:.3f}".rjust(34))
        print(f"{seed:4d} " + " ".join(cells), flush=True)
    print()
    print("| truncation_mass | truth outside the region (seeds) | exact mass inside < 0.99 | median prior share |")
    print("|---|---|---|---|")
    for m, t in table.items():
        cut = ", ".join(f"{s} ({v:.2f})" for s, v in t["cut"]) or "none"
        share = sorted(t["share"])[len(t["share"]) // 2]
        print(f"| {m} | {', '.join(map(str, t['outside'])) or 'none'} | {len(t['cut'])} of {args.seeds}: {cut} | {share:.2f} |")


if __name__ == "__main__":
    main()
