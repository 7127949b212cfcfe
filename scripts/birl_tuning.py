"""Why BIRL fails on 40x40 RBF problems, and its dev-set tuning (docs/tuning.md).

Two parts, on the problem of ``configs/gridworld-features-dev-birl.yaml`` (a feature
reward of 4 RBF bumps, gamma 0.95, n = 50 optimal pairs, truths drawn from the prior):

1. ``--diagnose``: for each truth, how informative the Boltzmann likelihood is at
   each ``alpha``: the spread of ``log L`` over prior draws (``sd``), how far the
   truth's ``log L`` lies above the prior draws' (``z``), the share of prior draws
   the truth beats, and the expert's Q-gap (best minus second best action at the
   visited states, in units of ``1 / alpha``: a gap far below ``1 / alpha`` means
   the Boltzmann policy is nearly uniform there, so the likelihood is flat).
2. the dev grid: BIRL at every ``alpha x step_size`` of the config's ``birl@...``
   variants on the dev truths, mean nEVD and seconds, and the rule stated in the
   config (lowest mean nEVD within the time budget, ties within one standard
   error to the cheaper setting) applied to the table.

    PYTHONPATH=$PWD python scripts/birl_tuning.py --diagnose --seeds 1000 1001
    PYTHONPATH=$PWD python scripts/birl_tuning.py --config configs/gridworld-features-dev-birl.yaml

3. ``--chains``: mixing. BIRL with ``--alpha``, ``--step``, ``--num-chains`` chains
   from prior draws, per truth and chain: acceptance, the chain's mean parameters and
   the nEVD of its mean reward, and ``log L`` at the chain's best visited point against
   ``log L`` at the truth. Chains that end in different places, each with its best
   ``log L`` below the truth's, are stuck (a mixing failure, not the likelihood's).

    PYTHONPATH=$PWD python scripts/birl_tuning.py --config configs/scale-features-64.yaml \\
        --chains --alpha 100 --step 0.2 --num-chains 4
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from baselines.birl.likelihood import ExpertCounts
from baselines.maxent import MaxEntMethod
from kdbirl.config import load_config
from kdbirl.harness import make_problem, run_inputs
from kdbirl.mdp.planning import value_iteration
from kdbirl.methods import get_method, register_method
from kdbirl.metrics import normalized_evd
from kdbirl.threads import use_single_thread


def diagnose(cfg, seeds: list[int], alphas: list[float], draws: int) -> list[dict]:
    rows = []
    for seed in seeds:
        inputs = run_inputs(cfg, seed)
        model, family, expert = inputs.model, inputs.family, inputs.expert
        counts = ExpertCounts.from_demonstrations(expert, model.n_states, model.n_actions)
        theta = family.sample_prior(draws, generator=torch.Generator().manual_seed(10_000 + seed))
        q_prior = value_iteration(model, family.rewards(theta)).q_values.reshape(draws, -1).numpy()
        q_true = value_iteration(model, inputs.reward).q_values
        top2 = q_true[counts.states].topk(2, dim=-1).values
        gap = (top2[:, 0] - top2[:, 1]).numpy()
        for alpha in alphas:
            ll_prior = np.array([counts.log_likelihood(q, alpha) for q in q_prior])
            ll_true = counts.log_likelihood(q_true.reshape(-1).numpy(), alpha)
            uniform = -float(counts.state_counts.sum() * math.log(model.n_actions))
            rows.append({
                "seed": seed, "alpha": alpha, "loglik_truth": ll_true, "loglik_uniform_policy": uniform,
                "loglik_prior_median": float(np.median(ll_prior)), "loglik_prior_sd": float(ll_prior.std()),
                "z_truth": float((ll_true - ll_prior.mean()) / max(ll_prior.std(), 1e-300)),
                "truth_beats": float((ll_true > ll_prior).mean()),
                "median_gap_times_alpha": float(np.median(gap) * alpha),
            })
            print(json.dumps(rows[-1]), flush=True)
    return rows


def chains(cfg, alpha: float, step: float, num_chains: int, steps: int) -> list[dict]:
    rows = []
    for seed in cfg.seeds:
        inputs = run_inputs(cfg, seed)
        problem, _ = make_problem(cfg, inputs.model, inputs.family, inputs.reward, seed)
        counts = ExpertCounts.from_demonstrations(inputs.expert, inputs.model.n_states, inputs.model.n_actions)
        settings = {"alpha": alpha, "step_size": step, "num_samples": steps - steps // 4, "warmup_steps": steps // 4,
                    "num_chains": num_chains, "init": "prior", "mode": "auto"}
        t0 = time.perf_counter()
        post = get_method("birl")(get_method("birl").Settings(**settings)).fit(problem, seed=seed, show_progress=False)
        secs = time.perf_counter() - t0

        def loglik(theta: torch.Tensor) -> float:
            q = value_iteration(inputs.model, inputs.family.rewards(theta[None].to(inputs.reward.dtype))[0]).q_values
            return counts.log_likelihood(q.reshape(-1).numpy(), alpha)

        ll_truth = loglik(inputs.true_params)
        by_chain = post.param_samples.reshape(num_chains, -1, inputs.family.dim)
        dens = post.extras["log_density"].reshape(num_chains, -1)
        acc = post.diagnostics["accept_prob_per_chain"]
        for c in range(num_chains):
            mean = by_chain[c].mean(0)
            best = by_chain[c][int(dens[c].argmax())]
            rows.append({"seed": seed, "chain": c, "accept": acc[c], "mean_params": [round(float(x), 3) for x in mean],
                         "nevd_chain_mean": float(normalized_evd(inputs.model, inputs.reward, inputs.family.rewards(mean[None])[0])),
                         "loglik_best_visited": loglik(best), "loglik_truth": ll_truth,
                         "true_params": [round(float(x), 3) for x in inputs.true_params]})
            print(json.dumps(rows[-1]), flush=True)
        print(json.dumps({"seed": seed, "nevd_pooled_mean": float(normalized_evd(inputs.model, inputs.reward, post.mean_reward)),
                          "seconds": secs}), flush=True)
    return rows


def dev_table(cfg, budget_s: float | None, keys: list[str] | None = None) -> dict:
    settings = {k: v for k, v in cfg.method_settings().items() if keys is None or k in keys}
    table = {}
    for key, s in settings.items():
        nevd, secs = [], []
        for seed in cfg.seeds:
            inputs = run_inputs(cfg, seed)
            problem, _ = make_problem(cfg, inputs.model, inputs.family, inputs.reward, seed)  # the run's expert
            method = get_method(key.split("@", 1)[0])(s)
            t0 = time.perf_counter()
            post = method.fit(problem, seed=seed, show_progress=False)
            secs.append(time.perf_counter() - t0)
            nevd.append(normalized_evd(inputs.model, inputs.reward, post.mean_reward))
            print(json.dumps({"key": key, "seed": seed, "nevd": nevd[-1], "seconds": secs[-1],
                              "accept": post.diagnostics.get("accept_prob")}), flush=True)
        table[key] = {"settings": s, "mean_nevd": float(np.mean(nevd)), "se": float(np.std(nevd, ddof=1) / math.sqrt(len(nevd)))
                      if len(nevd) > 1 else 0.0, "mean_s": float(np.mean(secs)), "nevd": nevd}
    within = {k: v for k, v in table.items() if budget_s is None or v["mean_s"] <= budget_s}
    best = min(within, key=lambda k: within[k]["mean_nevd"])
    # ties: within one standard error of the best, the cheapest wins
    tied = [k for k, v in within.items() if v["mean_nevd"] <= within[best]["mean_nevd"] + within[best]["se"]]
    chosen = min(tied, key=lambda k: within[k]["mean_s"])
    print(json.dumps({"best": best, "chosen": chosen, "table": {k: {x: v[x] for x in ("mean_nevd", "se", "mean_s")}
                                                                  for k, v in table.items()}}, default=str))
    return table


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="configs/gridworld-features-dev-birl.yaml")
    p.add_argument("--diagnose", action="store_true", help="likelihood informativeness per alpha, no sampling")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="override the config's seeds")
    p.add_argument("--alphas", type=float, nargs="+", default=[1.0, 10.0, 30.0, 100.0])
    p.add_argument("--draws", type=int, default=200, help="prior draws for --diagnose")
    p.add_argument("--keys", nargs="+", default=None, help="run only these methods keys of the config")
    p.add_argument("--chains", action="store_true", help="per-chain mixing check (see the docstring)")
    p.add_argument("--alpha", type=float, default=100.0, help="--chains: BIRL's alpha")
    p.add_argument("--step", type=float, default=0.2, help="--chains: BIRL's step size")
    p.add_argument("--num-chains", type=int, default=4, help="--chains: chains from prior draws")
    p.add_argument("--steps", type=int, default=2000, help="--chains: steps per chain, a quarter warm-up")
    p.add_argument("--budget-s", type=float, default=None, help="time budget per run for the rule")
    args = p.parse_args()
    use_single_thread()
    register_method("maxent", MaxEntMethod)  # before the package is reinstalled with its entry point
    cfg = load_config(args.config)
    if args.seeds is not None:
        cfg = cfg.model_copy(update={"seeds": args.seeds})
    if cfg.sweep is not None:  # one sweep value: the last (the l = 64 config has only that)
        cfg = cfg.with_sweep_value(cfg.sweep.values[-1])
    if args.chains:
        chains(cfg, args.alpha, args.step, args.num_chains, args.steps)
    elif args.diagnose:
        diagnose(cfg, cfg.seeds, args.alphas, args.draws)
    else:
        dev_table(cfg, args.budget_s, args.keys)


if __name__ == "__main__":
    main()
