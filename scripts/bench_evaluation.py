"""Policy evaluation by route: the rule's choice (``auto``) against the iterative route and the
direct solve forced, on ICU-Sepsis (gamma 0.9 and 0.99; needs kdbirl[sepsis]) and a slip
Gridworld, in the same run. The table of ``docs/evaluation.md``.

Rows: one deterministic greedy policy; "smooth" rewards are feature rewards (Gaussian on the
grid), "random" Gaussian ones; 1 or 100 reward columns. Single-threaded.

Then the low-rank route near a reference (posterior-like policies, ICU-Sepsis): 100 policies x 1
reward column and 1 policy x 100 columns, against the same routes.

``python scripts/bench_evaluation.py [--repeats 2]``
"""
from __future__ import annotations

import argparse
import timeit

import torch

from kdbirl.threads import use_single_thread


def _best(fn, repeats: int) -> float:
    """Best of ``repeats`` single calls (``timeit``'s convention)."""
    return min(timeit.repeat(fn, number=1, repeat=repeats))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=2, help="timings per cell (the best is printed)")
    args = p.parse_args()
    use_single_thread()
    from kdbirl.envs import gridworld_model
    from kdbirl.mdp import planning
    from kdbirl.mdp.direct import route_plan

    models = [("grid 32 slip 0.1 gamma 0.99", gridworld_model(32, slip=0.1, gamma=0.99))]
    try:
        from kdbirl.envs.sepsis import Sepsis

        models = [(f"ICU-Sepsis gamma {g}", Sepsis({"inadmissible": "restrict", "gamma": g}).model())
                  for g in (0.9, 0.99)] + models
    except ImportError as exc:
        print(f"# ICU-Sepsis skipped: {exc}")
    print(f"{'model':28s} {'rewards':10s} {'plan':24s} {'auto ms':>8s} {'iterative ms':>13s} {'direct ms':>10s}")
    for name, model in models:
        gen = torch.Generator().manual_seed(0)
        S = model.n_states
        if model.features.shape[1] >= 4 and name.startswith("ICU"):
            smooth = (torch.rand(100, 4, dtype=torch.float64, generator=gen) * 2 - 1) @ model.features[:, :4].T
        else:
            smooth = torch.randn(100, S, dtype=torch.float64, generator=gen)
        random = torch.randn(100, S, dtype=torch.float64, generator=gen)
        policy = planning.value_iteration(model, smooth[:1]).q_values.argmax(-1)[0]
        planning.policy_evaluation(model, policy, smooth[:1], route="direct")  # caches and the probe, outside
        for label, R in (("smooth 1", smooth[:1]), ("random 1", random[:1]), ("smooth 100", smooth)):
            plan = route_plan(model, 1, R.shape[0], 1e-10, float(R.abs().max()))
            text = "sweeps" if not plan.direct else (f"trial {plan.trial_sweeps}, direct" if plan.trial_sweeps
                                                     else "direct")
            auto = _best(lambda: planning.policy_evaluation(model, policy, R), args.repeats)
            iterative = _best(lambda: planning.policy_evaluation(model, policy, R, route="iterative"), args.repeats)
            direct = _best(lambda: planning.policy_evaluation(model, policy, R, route="direct"), args.repeats)
            print(f"{name:28s} {label:10s} {text:24s} {auto * 1e3:8.1f} {iterative * 1e3:13.1f} {direct * 1e3:10.1f}")
    near_reference(models, args.repeats)


def near_reference(models, repeats: int) -> None:
    """The low-rank route (:mod:`kdbirl.mdp.lowrank`) on posterior-like policies: the optimal
    policies of feature rewards spread around a mean (weights + ``spread`` * N(0, 1)), evaluated
    exactly near the mean's optimal policy, against the routes of ``policy_evaluation``. The
    low-rank time includes building the reference's inverse (its cache is emptied each repeat)."""
    from kdbirl.mdp import planning
    from kdbirl.mdp.lowrank import ReferenceInverse, fits
    from kdbirl.mdp.optimality import optimal_policies

    print(f"\n{'model (near a reference)':28s} {'case':26s} {'mean d':>6s} {'low-rank ms':>11s} {'auto ms':>8s} "
          f"{'iterative ms':>13s} {'max |diff|':>10s}")
    for name, model in models:
        if not name.startswith("ICU") or not fits(model):
            continue
        gen = torch.Generator().manual_seed(1)
        phi = model.features[:, :4]
        w = torch.rand(4, dtype=torch.float64, generator=gen) * 2 - 1
        mean = optimal_policies(model, (w @ phi.T)[None]).first_action[0]
        for spread in (0.1, 0.5):
            W = w + spread * torch.randn(100, 4, dtype=torch.float64, generator=gen)
            policies = optimal_policies(model, W @ phi.T).first_action
            d = float((policies != mean).sum(1).double().mean())
            truth = (w @ phi.T)[None]
            cases = [(f"100 policies x 1 (spread {spread})", policies, truth)]
            if spread == 0.1:
                cases.append(("1 policy x 100 columns", policies[:1], W @ phi.T))
            for label, pol, R in cases:
                def low_rank():
                    object.__setattr__(model, "_reference_inverses", [])  # its build is part of the time
                    return ReferenceInverse.of(model, mean).evaluate(pol, R).values
                t_low = _best(low_rank, repeats)
                t_auto = _best(lambda: planning.policy_evaluation(model, pol, R), repeats)
                t_it = _best(lambda: planning.policy_evaluation(model, pol, R, route="iterative"), repeats)
                diff = float((low_rank() - planning.policy_evaluation(model, pol, R, route="iterative")).abs().max())
                print(f"{name:28s} {label:26s} {d:6.0f} {t_low * 1e3:11.1f} {t_auto * 1e3:8.1f} {t_it * 1e3:13.1f} "
                      f"{diff:10.1e}")


if __name__ == "__main__":
    main()
