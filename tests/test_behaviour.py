"""Evaluation without a true reward: logged demonstrations with no truth, held-out fit and references."""
import json
import math

import torch

from kdbirl.behaviour import behaviour_metrics, policy_fit, uniform_policy
from kdbirl.cli import main
from kdbirl.demos import Demonstrations, expert_demonstrations
from kdbirl.demos_io import save_demonstrations
from kdbirl.envs import gridworld_model

CONFIG = """
name: logged-no-truth
seeds: [0]
env: {size: 4, horizon: 8}
reward: {family: linear}
demos: {file: demos.npz, training_pairs: 300, training_rewards: 30, agent: boltzmann, alpha: 5.0}
methods:
  kdbirl: {inference: grid, grid_resolution: 21}
  avril: {steps: 200}
show_progress: false
"""


def test_policy_fit_of_known_policies():
    model = gridworld_model(3)
    pairs = Demonstrations(torch.tensor([0, 1, 2]), torch.tensor([1, 1, 4]), torch.tensor([1, 2, 2]),
                           torch.tensor([1, 4, -1]), torch.zeros(3, dtype=torch.long))
    u = policy_fit(uniform_policy(model), pairs)
    assert math.isclose(u["loglik"], math.log(1 / 5)) and math.isclose(u["agreement"], 0.2)
    det = torch.zeros(9, 5, dtype=torch.float64)
    det[:, 1] = 1.0
    assert math.isclose(policy_fit(det, pairs)["agreement"], 2 / 3)


def test_logged_expert_without_truth_is_scored_on_held_out_episodes(tmp_path):
    model = gridworld_model(4)
    reward = model.features @ torch.tensor([1.0, 1.0], dtype=torch.float64)
    pairs = expert_demonstrations(model, reward, 80, horizon=8, seed=1)  # 10 episodes
    save_demonstrations(tmp_path / "demos.npz", pairs)
    (tmp_path / "c.yaml").write_text(CONFIG)
    assert main(["run", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "out")]) == 0
    run = json.loads((tmp_path / "out" / "results.json").read_text())["runs"][0]
    assert run["true_reward"] is None and run["heldout_pairs"] == 16  # the last 2 of 10 episodes
    assert len(run["expert_pairs"]) == 64
    ref = run["reference"]["uniform"]
    assert math.isclose(ref["loglik"], math.log(0.2)) and ref["task_return"] is None
    kd = run["methods"]["kdbirl"]
    lo, hi = kd["posterior_interval_params"]
    assert all(a <= m <= b for a, m, b in zip(lo, kd["posterior_mean_params"], hi))
    # the expert is optimal for beta = (1, 1): the posterior mean's greedy policy explains held-out actions
    assert kd["metrics"]["agreement_greedy"] >= 0.8
    assert kd["metrics"]["heldout_loglik_greedy"] > ref["loglik"]
    assert run["methods"]["avril"]["posterior_mean_params"] is None


def test_behaviour_metrics_on_the_true_reward_beat_a_wrong_one():
    model = gridworld_model(4)
    reward = model.features @ torch.tensor([1.0, -1.0], dtype=torch.float64)
    held = expert_demonstrations(model, reward, 40, horizon=8, seed=7)
    right = behaviour_metrics(model, reward, held, alpha=5.0)
    wrong = behaviour_metrics(model, -reward, held, alpha=5.0)
    assert right["agreement_greedy"] == 1.0 and wrong["agreement_greedy"] < 0.5
    assert right["heldout_loglik_boltzmann"] > wrong["heldout_loglik_boltzmann"]
