"""Which change calibrates KD-BIRL? SBC of candidate fixes on one problem, side by side.

Every candidate is measured on the same simulations (truth from the prior,
expert data as the harness makes it, exact grid posterior, L = 99 draws):

- ``paper``: the plain CKDE with the paper's settings (``calibration: none``);
- ``h'=...``: wider reward kernels (more training rewards averaged per evaluation);
- ``K=1000``: ten times the training rewards and pairs;
- ``per-trajectory``: the likelihood to the power ``n_traj / n`` (as if only
  one pair per trajectory were independent);
- ``tempered``: the power ``tau`` chosen by simulation on the prior inside
  ``fit_likelihood`` (:mod:`kdbirl.likelihood.tempering`), the new default;
- ``oracle tau``: the best power on these very simulations (a bound, not a method).

Usage::

    python scripts/calibration_study.py configs/sbc-fig1-optimal.yaml --sims 100
"""
from __future__ import annotations

import argparse
import math
import time

import torch

from kdbirl.threads import use_single_thread


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("config")
    p.add_argument("--sims", type=int, default=100)
    p.add_argument("--draws", type=int, default=99)
    args = p.parse_args()
    use_single_thread()
    from kdbirl.config import load_config
    from kdbirl.demos import encode_pairs
    from kdbirl.harness import environment, make_problem
    from kdbirl.inference import grid_posterior
    from kdbirl.pipeline import KDBIRL
    from kdbirl.posterior import Posterior
    from kdbirl.studies.rank_tests import chi_square_test, coverage_from_ranks, mean_resultant_length
    from kdbirl.studies.sbc import posterior_draws, ranks_with_ties, simulation_seeds

    cfg = load_config(args.config)
    model, family = environment(cfg)
    horizon = cfg.env.horizon or 2 * cfg.env.size
    d = cfg.demos
    variants = {  # name: (K, m, h', power rule)
        "paper": (d.training_rewards, d.training_pairs, 0.03, "one"),
        "h'=0.1": (d.training_rewards, d.training_pairs, 0.1, "one"),
        "h'=0.3": (d.training_rewards, d.training_pairs, 0.3, "one"),
        "h'=1": (d.training_rewards, d.training_pairs, 1.0, "one"),
        "K=1000": (10 * d.training_rewards, 10 * d.training_pairs, 0.03, "one"),
        "per-trajectory": (d.training_rewards, d.training_pairs, 0.03, "traj"),
        "tempered": (d.training_rewards, d.training_pairs, 0.03, "calibrated"),
    }
    grid_points = grid_posterior(lambda th: torch.zeros(th.shape[0], dtype=torch.float64), family,
                                 resolution=101).points
    taus_oracle = [float(t) for t in torch.logspace(-2.5, 0, 26)]
    ranks = {k: [] for k in list(variants) + [f"oracle tau={t:.3g}" for t in taus_oracle]}
    mrl = {k: [] for k in ranks}
    chosen = []
    t0 = time.perf_counter()
    for i in range(args.sims):
        truth_seed, data_seed, method_seed, draws_seed = simulation_seeds(cfg, i)
        theta = family.sample_prior(1, generator=torch.Generator().manual_seed(truth_seed))[0]
        problem, _ = make_problem(cfg, model, family, family.rewards(theta), data_seed)
        n = len(problem.expert)
        for name, (K, m, hr, rule) in variants.items():
            kd = KDBIRL(model, family, training_rewards=K, training_pairs=m, horizon=horizon, agent=d.agent,
                        alpha=d.alpha, inference="grid", reward_bandwidth=hr,
                        calibration="tempering" if rule == "calibrated" else "none")
            lik = kd.fit_likelihood(seed=method_seed, show_progress=False, expert_pairs=n)
            lik.set_expert(encode_pairs(model, problem.expert.states, problem.expert.actions, "coords_move"))
            tau = {"one": 1.0, "traj": math.ceil(n / horizon) / n}.get(rule)
            if rule == "calibrated":
                tau = kd.tempering.tau
                chosen.append(tau)
            powers = [(name, tau)] + ([(f"oracle tau={t:.3g}", t) for t in taus_oracle] if name == "paper" else [])
            ll = lik(None, grid_points)  # one evaluation; every power reuses it
            for key, power in powers:
                probs = grid_posterior(lambda th, pw=power: pw * ll, family, resolution=101).probs
                post = Posterior("grid", family.rewards(grid_points), param_samples=grid_points, weights=probs)
                draws = posterior_draws(post, args.draws, torch.Generator().manual_seed(draws_seed))
                angle = torch.atan2(draws.params[:, 1], draws.params[:, 0])
                truth = torch.atan2(theta[1], theta[0])
                ranks[key].append(int(ranks_with_ties(truth[None], angle[:, None],
                                                      torch.Generator().manual_seed(draws_seed))[0]))
                mrl[key].append(float(mean_resultant_length(angle)))
    print(f"{cfg.name}: {args.sims} simulations, L = {args.draws}, {time.perf_counter() - t0:.0f} s")
    if chosen:
        print(f"tempered: tau chosen per simulation's likelihood: median {torch.tensor(chosen).median():.3g}, "
              f"range {min(chosen):.3g}-{max(chosen):.3g}")
    print(f"{'variant':24s} {'chi2 p':>9s} {'cov50':>6s} {'cov90':>6s} {'MRL':>5s}  histogram (10 bins)")
    for key, r in ranks.items():
        chi = chi_square_test(torch.tensor(r), args.draws, bins=10)
        cov = coverage_from_ranks(torch.tensor(r), args.draws)
        print(f"{key:24s} {chi.p_value:9.2g} {cov['0.5']:6.2f} {cov['0.9']:6.2f} {sum(mrl[key]) / len(mrl[key]):5.2f}"
              f"  {list(chi.counts)}")


if __name__ == "__main__":
    main()
