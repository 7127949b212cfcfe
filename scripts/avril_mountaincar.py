"""Why AVRIL is worse than a uniform policy on MountainCar dev truth 1402 (docs/tuning.md, "MountainCar: every method").

On ``configs/mountaincar-dev-all.yaml``'s truth 1402 (positive at 99 % of the 41 x 41 nodes: staying
out pays, the expert never goes to the flag and its 2000 pairs sit on 15 node states) AVRIL's
posterior mean scored nEVD 2.0-4.0 at every setting tried. This script fits AVRIL with the dev
config's setting (``--steps``, ``--lams``) and prints, per truth, what separates the candidate causes:

- ``nEVD``: of AVRIL's mean reward, as the harness scores it;
- ``visited``: how many distinct node states the expert's pairs visit; ``corr vis.`` / ``corr all``
  the Pearson correlation of the mean with the truth on those states / on every non-goal node;
  ``pos.``: the fraction of non-goal nodes where the mean (the truth) is positive;
- ``truth vis.``: nEVD of the hybrid that is the truth on the visited states and AVRIL's mean
  elsewhere, ``AVRIL vis.`` the reverse: which of the two sets of states drives the nEVD;
- ``projected`` / ``cos(w)``: the least-squares projection of the mean onto the reward features
  (the truth lies in their span) and the cosine of its weights to the truth's;
- ``P(goal)`` / ``P(visited)``: the probability that the optimal policy of the mean (of the truth)
  is at the flag / on one of the expert's visited states after gymnasium's 200 steps from the start
  distribution: the apprentice's behaviour; ``above vis.``: the fraction of non-goal nodes where the
  mean exceeds its largest value on the visited states (its extrapolation outbids the data);
- ``matched``: the fraction of the expert's pairs whose action AVRIL's Q network (on the pairs'
  own continuous observations) takes greedily; ``Q-policy``: the nEVD of the Q network's greedy
  policy at the nodes scored as a policy, ``(J* - J_pi) / (J* - J_uniform)`` under the truth:
  how well AVRIL imitates, apart from the reward it infers; ``final loss``: the fit's last full-data
  negative log-likelihood of the expert's actions per pair.

``PYTHONPATH=$PWD python scripts/avril_mountaincar.py [--seeds 1400 1401 1402] [--lams 1]``
(single-threaded, tens of CPU seconds per fit).
"""
from __future__ import annotations

import argparse

import torch

from kdbirl.threads import use_single_thread


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/mountaincar-dev-all.yaml")
    p.add_argument("--seeds", type=int, nargs="+", default=[1402])
    p.add_argument("--lams", type=float, nargs="+", default=[1.0], help="AVRIL's TD weights to fit")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--horizon", type=int, default=200, help="steps for P(goal)")
    args = p.parse_args()
    use_single_thread()

    from baselines.avril import AVRILMethod
    from kdbirl.config import load_config
    from kdbirl.harness import make_problem, run_inputs
    from kdbirl.mdp.planning import (deterministic_greedy, expected_return, policy_transitions, uniform_policy,
                                     value_iteration)
    from kdbirl.metrics import normalized_evd

    cfg = load_config(args.config)
    print("| truth | lam | nEVD | visited | corr vis. | corr all | pos. (truth) | truth vis. | AVRIL vis. | "
          "projected | cos(w) | P(goal) (truth) | P(visited) (truth) | above vis. | matched | Q-policy | final nll |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        inputs = run_inputs(cfg, seed)
        problem, _ = make_problem(cfg, inputs.model, inputs.family, inputs.reward, seed)
        model, truth = inputs.model, inputs.reward.to(torch.float64)
        live = ~model.terminal_mask
        phi = model.features.to(torch.float64)[live]
        w = torch.linalg.lstsq(phi, truth[live, None]).solution[:, 0]
        visited = torch.zeros(model.n_states, dtype=torch.bool)
        visited[problem.expert.states] = True
        visited &= live
        goal = torch.nonzero(model.terminal_mask)[:, 0]

        def nevd(r: torch.Tensor) -> float:
            return float(normalized_evd(model, truth, r))

        def occupancy(r: torch.Tensor) -> tuple[float, float]:
            """(P(goal), P(on a visited state)) after the horizon, under the optimal policy of ``r``."""
            P = policy_transitions(model, deterministic_greedy(value_iteration(model, r).q_values)[None])[0]
            d = model.start_distribution.to(torch.float64)
            for _ in range(args.horizon):
                d = d @ P
            return float(d[goal].sum()), float(d[visited].sum())

        def corr(a: torch.Tensor, mask: torch.Tensor) -> float:
            return float(torch.corrcoef(torch.stack([a[mask], truth[mask]]))[0, 1])

        j_star = float(expected_return(model, value_iteration(model, truth).q_values.argmax(-1), truth))
        j_unif = float(expected_return(model, uniform_policy(model), truth))
        (truth_goal, truth_vis), truth_pos = occupancy(truth), float((truth[live] > 0).double().mean())
        quads = problem.expert.quadruples()
        obs = (2.0 * problem.simulator.normalise(quads.observations) - 1.0).to(torch.float32)
        for lam in args.lams:
            method = AVRILMethod({"steps": args.steps, "lam": lam})
            post = method.fit(problem, seed=seed, show_progress=False)
            mean = post.mean_reward.to(torch.float64)
            w_hat = torch.linalg.lstsq(phi, mean[live, None]).solution[:, 0]
            projected = torch.zeros_like(truth)
            projected[live] = phi @ w_hat
            q = post.extras["q_values"]
            q_policy = (j_star - float(expected_return(model, q.argmax(-1), truth))) / (j_star - j_unif)
            with torch.no_grad():
                matched = float((method.network.q_values(obs).argmax(-1) == quads.actions).double().mean())
            loss = post.diagnostics["final_nll"]
            above = float((mean[live] > mean[visited].max()).double().mean())
            goal_p, vis_p = occupancy(mean)
            print(f"| {seed} | {lam:g} | {nevd(mean):.3f} | {int(visited.sum())} | {corr(mean, visited):.2f} | "
                  f"{corr(mean, live):.2f} | {float((mean[live] > 0).double().mean()):.2f} ({truth_pos:.2f}) | "
                  f"{nevd(torch.where(visited, truth, mean)):.3f} | {nevd(torch.where(visited, mean, truth)):.3f} | "
                  f"{nevd(projected):.3f} | {float(torch.nn.functional.cosine_similarity(w_hat, w, dim=0)):.2f} | "
                  f"{goal_p:.2f} ({truth_goal:.2f}) | {vis_p:.2f} ({truth_vis:.2f}) | {above:.2f} | {matched:.2f} | "
                  f"{q_policy:.3f} | {loss:.3f} |", flush=True)
            print("  final loss terms:", {k: round(v, 3) for k, v in post.diagnostics.items() if k.startswith("final_")},
                  "| w_hat", [round(float(v), 2) for v in w_hat], "w", [round(float(v), 2) for v in w], flush=True)
            if int(visited.sum()) <= 30:  # a parked expert: the visited states' rewards side by side
                print("  mean on visited", [round(float(v), 2) for v in mean[visited]],
                      "| truth on visited", [round(float(v), 2) for v in truth[visited]], flush=True)


if __name__ == "__main__":
    main()
