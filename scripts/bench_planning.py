"""Benchmark: batched value iteration against a loop of single solves, and
training-set generation. Prints its figures; targets from issue 2.

    .venv/bin/python scripts/bench_planning.py
"""
from __future__ import annotations

import argparse
import time

import torch

from kdbirl.demos import training_set
from kdbirl.envs import gridworld_model
from kdbirl.planning import value_iteration
from kdbirl.rewards import LinearReward
from kdbirl.threads import use_single_thread


def _time(fn, repeat: int = 1) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rewards", type=int, default=1000)
    parser.add_argument("--loop-sample", type=int, default=100,
                        help="single solves actually timed at l=32; the loop time is scaled to --rewards")
    args = parser.parse_args()
    use_single_thread()  # see kdbirl.threads; both sides of the comparison run on one thread
    torch.manual_seed(0)
    K = args.rewards
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"{'case (K = %d rewards)' % K:<42}{'seconds':>10}{'target':>22}{'status':>8}")
    for size, slip in ((8, 0.0), (8, 0.1), (32, 0.0), (32, 0.1)):
        model = gridworld_model(size, slip=slip)
        R = torch.randn(K, model.n_states, dtype=torch.float64)
        value_iteration(model, R[:2])  # warm-up
        batched = _time(lambda: value_iteration(model, R), repeat=2)
        n_loop = K if size == 8 else min(K, args.loop_sample)
        loop = _time(lambda: [value_iteration(model, R[k]) for k in range(n_loop)]) * K / n_loop
        scaled = "" if n_loop == K else f" (timed {n_loop}, scaled)"
        print(f"{f'value iteration l={size} slip={slip}, batched':<42}{batched:>10.3f}")
        print(f"{f'  loop of {K} single solves{scaled}':<42}{loop:>10.3f}")
        speedup = loop / batched
        # the target is set on the paper's Gridworld: l = 8, deterministic
        paper = size == 8 and slip == 0.0
        target = ">= 20x" if paper else "(reported)"
        status = ("PASS" if speedup >= 20 else "FAIL") if paper else ""
        print(f"{f'  speed-up':<42}{speedup:>9.1f}x{target:>22}{status:>8}")
    model = gridworld_model(8)
    fam = LinearReward(model)
    t = _time(lambda: training_set(model, fam, K, 100_000, horizon=16, seed=0, show_progress=False))
    print(f"{f'training set l=8, K={K}, m=100000':<42}{t:>10.3f}{'< 30 s':>22}{'PASS' if t < 30 else 'FAIL':>8}")


if __name__ == "__main__":
    main()
