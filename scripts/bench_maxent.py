"""MaxEnt IRL's cost (baselines/maxent): the discounted visits by the CSR route against the padded
route it replaced, and whole fits on ICU-Sepsis with each, timed in the same run.

Rows, each beside its reference on the same machine state (CPU seconds, best of ``--repeats``):

- ``discounted_visits`` of one soft-optimal policy from a signed start (what each gradient step
  computes) on ICU-Sepsis (716 states, 25 actions, 213 padded successors per pair), on a 32 x 32
  Gridworld with slip 0.1 and on a deterministic 64 x 64 Gridworld; the largest difference of
  the two routes' values is printed (both sum the same series to ``tol``); and, as a third
  candidate that was not taken, the sparse direct solve of ``(I - gamma P_pi)^T x = start``
  (SciPy's ``splu`` of :func:`kdbirl.mdp.direct.system_matrix`, as the policy evaluation's direct
  route factors it) against the CSR series, with their largest difference (the series' truncation);
- one MaxEnt fit on ``configs/sepsis-synthetic.yaml``'s problem (the dev truth of seed 1300) for
  ``--fit-iter`` Adam steps with each route, and the CSR route's fit at the method's defaults
  (to its stop rule), with the split between soft value iteration and the visits.

The padded route is swapped into the fit by patching the module's ``discounted_visits`` with
its ``route="padded"`` form (the method has no setting for it: the CSR route is the only one
it needs). Needs kdbirl[sepsis]. Single-threaded.
``PYTHONPATH=$PWD python scripts/bench_maxent.py [--repeats 3] [--fit-iter 20] [--visits-only]``
"""
from __future__ import annotations

import argparse
import functools
import platform
import time
import timeit
from unittest import mock

import torch

from kdbirl.threads import use_single_thread


def _best(fn, repeats: int) -> float:
    """Best of ``repeats`` single calls' CPU time (``timeit``'s convention, process time)."""
    return min(timeit.Timer(fn, timer=time.process_time).repeat(number=1, repeat=repeats))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="timings per visits row (the best is printed)")
    p.add_argument("--fit-iter", type=int, default=20, help="Adam steps of the fits timed with both routes")
    p.add_argument("--visits-only", action="store_true", help="the visits rows only (no fits)")
    args = p.parse_args()
    use_single_thread()

    import baselines.maxent.soft as soft
    from baselines.maxent import MaxEntMethod, discounted_visits, soft_value_iteration
    from kdbirl.config import load_config
    from kdbirl.envs import gridworld_model
    from kdbirl.envs.sepsis import Sepsis
    from kdbirl.harness import make_problem, run_inputs
    from kdbirl.mdp.direct import system_matrix
    from scipy.sparse.linalg import splu

    gen = torch.Generator().manual_seed(0)
    print(f"# torch {torch.__version__}, {platform.machine()}, 1 thread; CPU seconds, best of {args.repeats}")
    print(f"{'row':58s} {'csr s':>9s} {'other s':>10s} {'speed-up':>9s} {'max |diff|':>11s}")
    print("# other: the padded route (the direct solve in the indented rows)")
    models = {
        "ICU-Sepsis (gamma 0.9, restricted)": Sepsis({"inadmissible": "restrict", "gamma": 0.9}).model(),
        "Gridworld 32 x 32, slip 0.1 (gamma 0.9)": gridworld_model(32, slip=0.1, gamma=0.9),
        "Gridworld 64 x 64, deterministic (gamma 0.9)": gridworld_model(64, gamma=0.9),
    }
    for name, model in models.items():
        S = model.n_states
        reward = torch.rand(1, S, dtype=torch.float64, generator=gen) * 2 - 1
        policy = soft_value_iteration(model, reward, tol=1e-8).policy
        start = torch.rand(S, dtype=torch.float64, generator=gen) - 0.5
        new = discounted_visits(model, policy, start, tol=1e-8)
        ref = discounted_visits(model, policy, start, tol=1e-8, route="padded")
        t_new = _best(lambda: discounted_visits(model, policy, start, tol=1e-8), args.repeats)
        t_ref = _best(lambda: discounted_visits(model, policy, start, tol=1e-8, route="padded"), args.repeats)
        print(f"{'visits, ' + name:58s} {t_new:9.4f} {t_ref:10.4f} {t_ref / t_new:8.1f}x "
              f"{float((new - ref).abs().max()):11.1e}")

        def direct():
            return splu(system_matrix(model, policy[0])).solve(start.numpy(), trans="T")

        t_dir = _best(direct, args.repeats)
        print(f"{'  direct solve instead (splu), ' + name:58s} {t_new:9.4f} {t_dir:10.4f} {t_dir / t_new:8.1f}x "
              f"{float(abs(direct() - new[0].numpy()).max()):11.1e}")
    if args.visits_only:
        return

    cfg = load_config("configs/sepsis-synthetic.yaml")
    inputs = run_inputs(cfg, 1300)
    problem, _ = make_problem(cfg, inputs.model, inputs.family, inputs.reward, 1300)

    def fit(max_iter: int | None = None):
        method = MaxEntMethod({} if max_iter is None else {"max_iter": max_iter})
        c0 = time.process_time()
        post = method.fit(problem, seed=0, show_progress=False)
        return time.process_time() - c0, post

    t_new, post_new = fit(args.fit_iter)
    with mock.patch.object(soft, "discounted_visits", functools.partial(soft.discounted_visits, route="padded")):
        t_ref, post_ref = fit(args.fit_iter)
    diff = float((post_new.mean_params - post_ref.mean_params).abs().max())
    print(f"{f'MaxEnt fit, ICU-Sepsis, {args.fit_iter} Adam steps':58s} {t_new:9.2f} {t_ref:10.2f} "
          f"{t_ref / t_new:8.1f}x {diff:11.1e}")

    spent = {"soft value iteration": 0.0, "visits": 0.0}

    def timed(fn, key):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                spent[key] += time.process_time() - c0
        return wrapper

    import baselines.maxent.method as method_module
    with mock.patch.object(method_module, "soft_value_iteration", timed(soft.soft_value_iteration, "soft value iteration")), \
            mock.patch.object(soft, "discounted_visits", timed(soft.discounted_visits, "visits")):
        t_full, post = fit()
    d = post.diagnostics
    print(f"MaxEnt fit, ICU-Sepsis, defaults (csr): {t_full:.2f} CPU s, {d['iterations']} steps, "
          f"converged {d['converged']}, {d['soft_vi_sweeps']} soft VI sweeps; "
          + ", ".join(f"{k} {v:.2f} s" for k, v in spent.items()))


if __name__ == "__main__":
    main()
