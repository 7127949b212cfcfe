"""The MountainCar discretisation's certificate and cost against the grid size.

For each grid (``--bins``, nodes per dimension), for the given true reward over
``(rbf features, bias)``: the time to build the interpolation MDP and solve it,
then :func:`kdbirl.envs.control_eval.certificate` (value-iteration bound,
Bellman residual off the nodes, predicted against simulated return, and the
return of the policy of the grid with ``2 b - 1`` nodes per dimension on the
same continuous reward, i.e. the measured optimality gap), and the expert's
return over gymnasium's 200 steps beside a random agent's. Single-threaded.

    python scripts/bench_mountaincar.py                          # gymnasium's reward, 21/31/41 nodes
    python scripts/bench_mountaincar.py --bins 31 --weights 0.8 -0.5 0.3 -0.9 0
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads its BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from kdbirl.envs.control_eval import certificate  # noqa: E402
from kdbirl.envs.mountaincar import MountainCar  # noqa: E402
from kdbirl.rewards import make_reward_family  # noqa: E402
from kdbirl.threads import use_single_thread  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bins", type=int, nargs="+", default=[21, 31, 41], help="nodes per dimension")
    p.add_argument("--weights", type=float, nargs="+", default=[0, 0, 0, 0, -1],
                   help="w over (rbf0..rbf3, bias); default: gymnasium's -1 per step")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--refine-max-states", type=int, default=7000,
                   help="largest refined grid to build (its dense model has 3 S^2 doubles)")
    args = p.parse_args()
    use_single_thread()
    rows = []
    for b in args.bins:
        t0 = time.perf_counter()
        car = MountainCar({"bins": [b, b], "gamma": args.gamma, "bias": True})
        model = car.model()
        reward = make_reward_family("features", model).rewards(torch.tensor(args.weights, dtype=torch.float64))
        car.task.plan(reward)
        solve_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        cert = certificate(car.task, reward, refine_max_states=args.refine_max_states)
        cert_s = time.perf_counter() - t1
        expert = car.task.policy_return(reward, reward, horizon=car.horizon)
        random = car.task.policy_return(None, reward, horizon=car.horizon)
        rows.append((b, cert, solve_s, cert_s, expert, random))
        print(f"bins {b}: done in {solve_s + cert_s:.1f} s", flush=True)
    print(f"\nweights {args.weights}, gamma {args.gamma}; returns discounted, value scale max|R|/(1-gamma)")
    head = ("bins", "S", "build+solve s", "VI bound", "Bellman max/mean", "predicted", "simulated",
            "pred. gap", "refined S", "refined", "refin. gap", "certificate s", "expert 200", "random 200")
    print(" | ".join(head))
    for b, c, solve_s, cert_s, expert, random in rows:
        ref = ("-", "-", "-") if c.refined_return is None else (
            str(c.refined_states), f"{c.refined_return:.3f}", f"{c.refinement_gap:.4f}")
        print(" | ".join([str(b), str(c.states), f"{solve_s:.2f}", f"{c.value_error_bound:.1e}",
                          f"{c.bellman_residual_max:.2f}/{c.bellman_residual_mean:.3f}", f"{c.predicted_return:.3f}",
                          f"{c.continuous_return:.3f}", f"{c.prediction_gap:.4f}", *ref, f"{cert_s:.1f}",
                          f"{expert:.3f}", f"{random:.3f}"]))


if __name__ == "__main__":
    main()
