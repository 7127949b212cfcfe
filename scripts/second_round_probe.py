"""Where KD-BIRL's second round goes on a problem: the first round's truncated region, the truth's place
in it, and the posterior means of one round against two (issue 27; ``docs/calibration.md``, "The
two-round conditional on every problem").

    PYTHONPATH=$PWD python scripts/second_round_probe.py --config configs/scale-features-64.yaml --seeds 0 1

For each seed: the config's truth, then per variant (the one-round conditional, and the two-round
candidate ``likelihood: conditional, rounds: 2, second_round_calibration: region, truncation_mass:
0.99``) the posterior mean and standard deviation of the parameters, nEVD and ``tau``; for the
two-round fit also the region's threshold, the truth's log density against it (inside or not), the
prior share the region holds and how far the second round's rewards lie from the truth.
"""
from __future__ import annotations

import argparse

from kdbirl.threads import use_single_thread

CANDIDATE = {"likelihood": "conditional", "rounds": 2, "second_round_calibration": "region", "truncation_mass": 0.99}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/scale-features-64.yaml")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = p.parse_args()
    use_single_thread()
    import torch

    import kdbirl.pipeline as pipeline
    from kdbirl.config import load_config
    from kdbirl.harness import make_problem, run_inputs
    from kdbirl.metrics import summarize

    cfg = load_config(args.config)
    cfg = cfg.with_sweep_value(cfg.sweep.values[0]) if cfg.sweep is not None else cfg
    base = dict(cfg.methods.get("kdbirl") or {})
    draws_inside_region = pipeline.truncated_prior_draws
    for seed in args.seeds:
        inputs = run_inputs(cfg, seed)
        problem, _ = make_problem(cfg, inputs.model, inputs.family, inputs.reward, seed)
        truth = inputs.true_params
        print(f"seed {seed}: truth {[round(x, 3) for x in truth.tolist()]}")

        def probed(log_density, propose, count, threshold):  # the second round's draws, and where the truth is
            params, share = draws_inside_region(log_density, propose, count, threshold)
            at_truth = float(log_density(truth[None].double())[0])
            far = (params - truth).norm(dim=1)
            print(f"  region: threshold {threshold:.2f}, truth's log density {at_truth:.2f} "
                  f"({'inside' if at_truth >= threshold else 'OUTSIDE'}), prior share {share:.3g}; second-round "
                  f"rewards' distance to the truth: min {float(far.min()):.3f}, median {float(far.median()):.3f}")
            return params, share

        pipeline.truncated_prior_draws = probed
        try:
            for name, extra in (("conditional, one round", {"likelihood": "conditional"}), ("two rounds", CANDIDATE)):
                settings = pipeline.KDBIRLSettings(**{**base, **extra})
                kd = pipeline.KDBIRL(problem.model, problem.family, training_rewards=problem.training_rewards,
                                     training_pairs=problem.training_pairs, horizon=problem.horizon,
                                     agent=problem.agent, alpha=problem.alpha, settings=settings)
                post = kd.fit(problem.expert, seed=seed, show_progress=False)
                theta = post.param_samples
                w = torch.full((theta.shape[0],), 1.0 / theta.shape[0], dtype=theta.dtype) if post.weights is None \
                    else post.weights
                mean = (w[:, None] * theta).sum(0)
                sd = (w[:, None] * (theta - mean) ** 2).sum(0).sqrt()
                m = summarize(inputs.model, inputs.reward, post, true_params=truth,
                              max_samples=cfg.metrics.posterior_evd_samples)
                print(f"  {name}: mean {[round(x, 3) for x in mean.tolist()]}, sd {[round(x, 3) for x in sd.tolist()]}, "
                      f"nEVD {m['nevd']:.4f}, tau {kd.tau:.4g}, h' {kd.likelihood.reward_bandwidth:.3g}")
        finally:
            pipeline.truncated_prior_draws = draws_inside_region


if __name__ == "__main__":
    main()
