"""Planning on ICU-Sepsis (716 states, 25 actions, 85 successors per pair): the CSR routes
against the padded ones they replace, timed in the same run (needs kdbirl[sepsis]).

Rows, each with its reference on the same machine state:

- policy evaluation of one deterministic policy, 4 reward columns (BIRL's feature
  tracker re-plans with this), and of 20 policies under one reward (the metrics'
  returns): ``P_pi`` in CSR form against the padded union of successors;
- value iteration of 30 feature rewards on the restricted model: masked pairs
  skipped by the backup against every pair backed up;
- policy evaluation, 1 policy x 100 reward columns and 100 policies x 1 column, and one
  policy at gamma 0.99: the route rule's choice (and the direct solve forced) against the
  iterative route of before the direct solve (``route="iterative"``);
- PolicyWalk steps per second on the config's features family (tracked mode).

Single-threaded. ``python scripts/bench_sepsis.py [--repeats 3]``
"""
from __future__ import annotations

import argparse
import platform
import timeit

import torch

from kdbirl.threads import use_single_thread


def _best(fn, repeats: int) -> float:
    """Best of ``repeats`` single calls (``timeit``'s convention)."""
    return min(timeit.repeat(fn, number=1, repeat=repeats))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="timings per row (the best is printed)")
    args = p.parse_args()
    use_single_thread()

    from baselines.birl import PolicyWalk
    from kdbirl.mdp import planning
    from kdbirl.demos import expert_demonstrations
    from kdbirl.envs.sepsis import Sepsis
    from kdbirl.mdp.sparse import allowed_transitions_csr, transitions_csr
    from kdbirl.rewards import FeatureReward

    model = Sepsis({"inadmissible": "restrict", "gamma": 0.9}).model()
    padded = model.replace()  # the same model with the padded route forced
    object.__setattr__(padded, "_sparse_rows_pay", False)
    gen = torch.Generator().manual_seed(0)
    W = torch.rand(30, 4, dtype=torch.float64, generator=gen) * 2 - 1
    rewards = W @ model.features.T
    policies = planning.value_iteration(model, rewards[:20]).q_values.argmax(-1)  # [20, S]
    F = model.features.T.contiguous()
    print(f"# torch {torch.__version__}, {platform.machine()}, 1 thread; best of {args.repeats}")
    print(f"# entries: all pairs {transitions_csr(model).values().numel()}, "
          f"admissible pairs {allowed_transitions_csr(model).values().numel()}")
    print(f"{'row':52s} {'new s':>9s} {'reference s':>12s} {'speed-up':>9s}")

    def row(name: str, new: float, ref: float) -> None:
        print(f"{name:52s} {new:9.4f} {ref:12.4f} {ref / new:8.1f}x")

    for m in (model, padded):  # build the cached structures outside the timings
        planning.policy_evaluation(m, policies[0], F[0])
    row("policy evaluation, 1 policy x 4 feature columns",
        _best(lambda: planning.policy_evaluation(model, policies[0], F), args.repeats),
        _best(lambda: planning.policy_evaluation(padded, policies[0], F), args.repeats))
    row("policy evaluation, 20 policies x 1 reward",
        _best(lambda: planning.policy_evaluation(model, policies, rewards[0]), args.repeats),
        _best(lambda: planning.policy_evaluation(padded, policies, rewards[0]), args.repeats))
    # the direct solve (kdbirl/mdp/direct.py) where the route rule takes it, against today's
    # iterative route; 100 reward columns from 100 feature weights, 100 greedy policies of them
    W100 = torch.rand(100, 4, dtype=torch.float64, generator=gen) * 2 - 1
    rewards100 = W100 @ model.features.T
    policies100 = planning.value_iteration(model, rewards100).q_values.argmax(-1)  # [100, S]
    planning.policy_evaluation(model, policies100[0], rewards100, route="direct")  # the probe, outside
    for name, pol, rew in (("1 policy x 100 reward columns", policies100[0], rewards100),
                           ("100 policies x 1 reward column", policies100, rewards100[0])):
        auto = planning.policy_evaluation(model, pol, rew)
        ref = planning.policy_evaluation(model, pol, rew, route="iterative")
        print(f"# {name}: auto takes the {'direct' if not torch.equal(auto, ref) else 'iterative'} route; "
              f"max |auto - iterative| = {float((auto - ref).abs().max()):.1e} (each within tol 1e-10)")
        row(f"policy evaluation, {name} (auto)",
            _best(lambda: planning.policy_evaluation(model, pol, rew), args.repeats),
            _best(lambda: planning.policy_evaluation(model, pol, rew, route="iterative"), args.repeats))
        row(f"policy evaluation, {name} (direct forced)",
            _best(lambda: planning.policy_evaluation(model, pol, rew, route="direct"), args.repeats),
            _best(lambda: planning.policy_evaluation(model, pol, rew, route="iterative"), args.repeats))
    slow = Sepsis({"inadmissible": "restrict", "gamma": 0.99}).model()
    planning.policy_evaluation(slow, policies100[0], rewards100[0])
    row("policy evaluation, gamma 0.99, 1 policy x 1 reward (auto)",
        _best(lambda: planning.policy_evaluation(slow, policies100[0], rewards100[0]), args.repeats),
        _best(lambda: planning.policy_evaluation(slow, policies100[0], rewards100[0], route="iterative"), args.repeats))
    unmasked_backup = model.replace(action_mask=None)
    bias = model.action_bias()

    def every_pair() -> None:  # the same solve with every pair backed up, masked after
        S, A = model.n_states, model.n_actions
        op = planning.backup_operator(unmasked_backup)
        V = rewards.T.contiguous()
        for _ in range(10_000):
            new = rewards.T + model.gamma * (op(V).view(S, A, -1) + bias[:, :, None]).amax(1)
            if float((new - V).abs().max()) < 1e-10:
                break
            V = new

    row("value iteration, 30 rewards (restricted model)",
        _best(lambda: planning.value_iteration(model, rewards), args.repeats), _best(every_pair, args.repeats))
    family = FeatureReward(model.features)
    reward = family.rewards(W[0])
    expert = expert_demonstrations(model, reward, 100, horizon=20, seed=0)
    walk = PolicyWalk(model, family, step_size=0.1, num_samples=200, warmup_steps=0, mode="tracked")
    post = walk.run(expert, seed=0, show_progress=False)
    print(f"PolicyWalk (tracked, features): {post.diagnostics['steps_per_second']:.1f} steps/s, "
          f"{post.diagnostics['replans']} re-plans in 200 steps")


if __name__ == "__main__":
    main()
