"""Why AVRIL is worse than a uniform policy on ICU-Sepsis synthetic (docs/tuning.md, "ICU-Sepsis synthetic").

On ``configs/sepsis-dev-baselines.yaml``'s dev truths (feature reward ``w . phi(s)`` over
[sofa, pc1, pc2, pc3], zero at the terminal states, n = 100 optimal pairs), AVRIL's posterior
mean gave nEVD 1.09-1.42 on two of three truths. This script fits AVRIL with the config's
settings (and any ``--lams``) and prints, per truth, what separates the candidate causes:

- ``nEVD``: of AVRIL's mean reward, as the harness scores it;
- ``term. 0``: of that mean with the three terminal states' rewards set to zero, the truth's
  value there (the model has no terminal mask, so AVRIL's reward head is evaluated at the
  terminal states' encoding, the zero feature vector, which it never saw in the data);
- ``shifted``: of that (terminals zero) moved by a constant at the patient states so that its mean over the patient (non-terminal)
  states equals the truth's: the level of the reward relative to the terminal states' zero, which
  the action likelihood cannot see (a softmax over actions is unchanged by a constant) and which
  decides whether an optimal agent prolongs the stay or ends it;
- ``projected``: of the least-squares projection of the mean onto the features (what AVRIL's
  reward says about the direction of ``w``; the truth is in that span), at the truth's level, with ``cos(w)`` the
  cosine of the projection's weights to the truth's, and ``corr`` the Pearson correlation of the
  mean with the truth over the patient states (``corr vis.`` over the states the expert visited);
- the truth itself moved by ``-/+ 1`` (one standard deviation of a feature, about the spread of
  ``w . phi``): how much the level alone moves nEVD on this model, and the fraction of the
  expert's actions that AVRIL's greedy policy reproduces;
- ``Q-policy``: the nEVD of AVRIL's Q-network's own greedy policy (admissible actions only),
  scored as a policy, ``(J* - J_pi) / (J* - J_uniform)`` under the truth: how well AVRIL imitates,
  apart from the reward it infers.

``PYTHONPATH=$PWD python scripts/avril_sepsis.py [--seeds 1300 1301 1302] [--lams 1 0.1]``
(needs kdbirl[sepsis]; single-threaded, seconds per fit).
"""
from __future__ import annotations

import argparse

import torch

from kdbirl.threads import use_single_thread


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/sepsis-dev-baselines.yaml")
    p.add_argument("--seeds", type=int, nargs="+", default=[1300, 1301, 1302])
    p.add_argument("--lams", type=float, nargs="+", default=[1.0, 0.1], help="AVRIL's TD weights to fit")
    p.add_argument("--steps", type=int, default=2000)
    args = p.parse_args()
    use_single_thread()

    from baselines.avril import AVRILMethod
    from kdbirl.config import load_config
    from kdbirl.envs.sepsis import N_PATIENT_STATES
    from kdbirl.harness import make_problem, run_inputs
    from kdbirl.mdp.planning import expected_return, uniform_policy, value_iteration
    from kdbirl.metrics import normalized_evd

    cfg = load_config(args.config)
    print("| truth | lam | nEVD | term. 0 | shifted | projected | cos(w) | corr | corr vis. | truth -1 | truth +1 | "
          "expert actions matched | Q-policy | AVRIL mean level | truth level |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        inputs = run_inputs(cfg, seed)
        problem, _ = make_problem(cfg, inputs.model, inputs.family, inputs.reward, seed)
        model, truth = inputs.model, inputs.reward.to(torch.float64)
        patient = torch.arange(model.n_states) < N_PATIENT_STATES  # 713, 714, 715: death, survival, sink
        phi = model.features.to(torch.float64)[patient]  # [S', 4]
        w = torch.linalg.lstsq(phi, truth[patient, None]).solution[:, 0]
        visited = torch.zeros(model.n_states, dtype=torch.bool)
        visited[problem.expert.states] = True
        visited &= patient

        def nevd(r: torch.Tensor) -> float:
            return float(normalized_evd(model, truth, r))

        def shift(r: torch.Tensor, c: float) -> torch.Tensor:
            return torch.where(patient, r + c, r)

        t_minus, t_plus = nevd(shift(truth, -1.0)), nevd(shift(truth, 1.0))
        j_star = float(expected_return(model, value_iteration(model, truth).q_values.argmax(-1), truth))
        j_unif = float(expected_return(model, uniform_policy(model), truth))
        for lam in args.lams:
            method = AVRILMethod({"encoding": "coords", "steps": args.steps, "lam": lam})
            post = method.fit(problem, seed=seed, show_progress=False)
            mean = post.mean_reward.to(torch.float64)
            level = float(mean[patient].mean() - truth[patient].mean())
            w_hat = torch.linalg.lstsq(phi, mean[patient, None]).solution[:, 0]
            projected = torch.zeros_like(truth)
            projected[patient] = phi @ w_hat
            projected = shift(projected, float(truth[patient].mean() - projected[patient].mean()))

            def corr(mask: torch.Tensor) -> float:
                return float(torch.corrcoef(torch.stack([mean[mask], truth[mask]]))[0, 1])

            q = post.extras["q_values"].masked_fill(~model.action_mask, -torch.inf)
            q_policy = (j_star - float(expected_return(model, q.argmax(-1), truth))) / (j_star - j_unif)
            matched = float((post.extras["policy"][problem.expert.states] == problem.expert.actions).double().mean())
            print(f"| {seed} | {lam:g} | {nevd(mean):.3f} | {nevd(torch.where(patient, mean, 0.0)):.3f} | "
                  f"{nevd(shift(torch.where(patient, mean, 0.0), -level)):.3f} | {nevd(projected):.3f} | "
                  f"{float(torch.nn.functional.cosine_similarity(w_hat, w, dim=0)):.2f} | {corr(patient):.2f} | "
                  f"{corr(visited):.2f} | {t_minus:.3f} | {t_plus:.3f} | {matched:.2f} | {q_policy:.3f} | "
                  f"{float(mean[patient].mean()):.3f} (terminals {float(mean[~patient].mean()):.3f}) | "
                  f"{float(truth[patient].mean()):.3f} |", flush=True)


if __name__ == "__main__":
    main()
