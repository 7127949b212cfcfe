"""MountainCar-v0 as a control task: gymnasium's physics, the interpolation MDP, its certificate,
continuous agents and the harness run (coarse grids, so the file runs in seconds)."""
import gymnasium as gym
import numpy as np
import pytest
import torch

from kdbirl import harness
from kdbirl.cli import main
from kdbirl.config import ConfigError, parse_config
from kdbirl.demos import Demonstrations, concat_demonstrations
from kdbirl.envs.control import RegularGrid
from kdbirl.envs.control_eval import certificate
from kdbirl.envs.mountaincar import MountainCar, MountainCarDynamics
from kdbirl.methods import Problem, get_method
from kdbirl.rewards import make_reward_family

COARSE = {"bins": [21, 21], "quadrature": 11}
W_TRUE = [0.8, -0.5, 0.3, -0.9]


@pytest.fixture(scope="module")
def car():
    return MountainCar(COARSE)


def test_dynamics_are_gymnasiums_step_for_step(car):
    """Our rollout of the planned agent, replayed action by action in gymnasium's own env."""
    task = car.task
    reward = make_reward_family("features", car.model()).rewards(torch.tensor(W_TRUE))
    env = gym.make("MountainCar-v0")
    for seed in (0, 1):
        env.reset(seed=seed)
        start = torch.tensor(np.asarray(env.unwrapped.state, dtype=np.float64))[None]
        trajs = task.rollout(task.plan(reward)[None], 1, 200, starts=start)
        obs, alive = trajs.observations[0], trajs.alive[0]
        for t in range(200):
            if not alive[t]:
                break
            _, _, terminated, truncated, _ = env.step(int(trajs.actions[0, t]))
            state = np.asarray(env.unwrapped.state, dtype=np.float64)
            np.testing.assert_allclose(obs[t + 1].numpy(), state, rtol=0, atol=1e-12)
            assert terminated == (not bool(alive[t + 1]))
            if terminated or truncated:
                break


def test_gymnasium_reward_reaches_the_goal_and_terminates_like_gymnasium():
    car = MountainCar({**COARSE, "bins": [31, 31], "bias": True, "rbf_count": 1})
    task = car.task
    reward = make_reward_family("features", car.model()).rewards(torch.tensor([0.0, -1.0]))  # -1 per step
    dyn = MountainCarDynamics()
    trajs = task.rollout(task.plan(reward)[None], task.quadrature, 200, starts=dyn.start_states(task.quadrature))
    ended = ~trajs.alive[:, -1]
    assert bool(ended.all())  # every start reaches the flag within gymnasium's 200 steps
    env = gym.make("MountainCar-v0")
    env.reset(seed=0)
    env.unwrapped.state = trajs.observations[0, 0].numpy().copy()
    steps = int(trajs.alive[0].sum())
    for t in range(steps):
        _, _, terminated, _, _ = env.step(int(trajs.actions[0, t]))
        assert terminated == (t == steps - 1)


def test_interpolation_weights_and_model_rows(car):
    grid = RegularGrid(torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 2.0]), (5, 3))
    x = torch.rand(200, 2, dtype=torch.float64) * torch.tensor([2.0, 2.0]) + torch.tensor([-1.0, 0.0])
    index, weight = grid.corners(x)
    assert torch.allclose(weight.sum(1), torch.ones(200, dtype=torch.float64), atol=1e-14) and (weight >= 0).all()
    # multilinear interpolation reproduces affine functions exactly, and is exact at nodes
    assert torch.allclose((grid.nodes[index] * weight[..., None]).sum(1), x, atol=1e-12)
    i, w = grid.corners(grid.nodes)
    assert torch.allclose((grid.nodes[i] * w[..., None]).sum(1), grid.nodes, atol=1e-12)
    model = car.model()
    P = model.transitions
    assert torch.allclose(P.sum(-1), torch.ones_like(P.sum(-1)), atol=1e-12) and (P >= 0).all()
    goal = car.task.goal
    assert torch.equal(P[goal, :, goal], torch.ones(3, dtype=torch.float64))
    assert model.terminal_mask.nonzero().flatten().tolist() == [goal]
    assert torch.equal(model.features[goal], torch.zeros(4, dtype=torch.float64))
    assert abs(float(model.start_distribution.sum()) - 1.0) < 1e-12


PREDICTION_BOUND = 0.05
REFINEMENT_BOUND = 0.05
"""Stated bounds on a 21 x 21 grid with a bump reward at gamma 0.99, in units of the value scale
max |R| / (1 - gamma) (measured: 0.011 and 0.0008; docs/envs.md has the table for gymnasium's reward)."""


def test_certificate_gap_below_bound(car):
    reward = make_reward_family("features", car.model()).rewards(torch.tensor(W_TRUE))
    cert = certificate(car.task, reward, samples=1024, tail=1e-3)  # returns to 0.001 of the scale
    assert cert.value_error_bound < 1e-6
    assert cert.prediction_gap < PREDICTION_BOUND
    assert cert.refined_states == car.task.refined().n_states > 4 * car.task.n_states - 400
    assert abs(cert.refinement_gap) < REFINEMENT_BOUND
    assert cert.bellman_residual_mean < cert.bellman_residual_max < cert.value_scale


def test_demonstrations_carry_observations_and_round_trip(car, tmp_path):
    reward = make_reward_family("features", car.model()).rewards(torch.tensor(W_TRUE))
    demos = car.agent_demonstrations(reward, n_trajectories=2, seed=3)
    assert demos.observations.shape == (len(demos), 2)
    assert torch.equal(demos.states, car.task.states_of(demos.observations))
    assert (demos.states != car.task.goal).all()
    again = car.agent_demonstrations(reward, n_trajectories=2, seed=3)
    assert torch.equal(demos.observations, again.observations)
    demos.save(tmp_path / "d.safetensors")
    back = Demonstrations.load(tmp_path / "d.safetensors")
    assert torch.equal(back.observations, demos.observations) and torch.equal(back.actions, demos.actions)
    pairs = car.agent_demonstrations(reward, n_pairs=37, seed=3)
    assert len(pairs) == 37 and pairs.next_observations.shape == (37, 2)


MC = {"name": "mc", "seeds": [0], "env": {"name": "mountaincar", "bins": [11, 11], "gamma": 0.9, "horizon": 30,
                                          "quadrature": 5},
      "reward": {"family": "features", "true": "sample"},
      "demos": {"expert_trajectories": 2, "training_rewards": 20, "training_pairs": 400},
      "methods": {"kdbirl": {"inference": "svi", "svi_steps": 50, "num_samples": 50, "calibration": "none",
                             "state_bandwidth": 0.01},
                  "avril": {"steps": 50}, "birl": {"num_samples": 10, "warmup_steps": 5}},
      "metrics": {"posterior_evd_samples": 10}, "show_progress": False}


@pytest.mark.parametrize("env, match", [
    ({"name": "mountaincar", "bins": [2, 40]}, r"^env.bins: got \[2, 40\]"),
    ({"name": "mountaincar", "colour": 1}, r"^env.colour: got 1, expected no such key"),
    ({"name": "mountaincar", "gamma": 1.0}, r"^env.gamma: got 1.0"),
    ({"name": "mountaincar", "rbf_width": 0}, r"^env.rbf_width: got 0"),
])
def test_bad_settings_name_the_key(env, match):
    with pytest.raises(ConfigError, match=match):
        parse_config({**MC, "env": env})


def test_cli_exits_2_on_a_bad_setting(tmp_path, capsys):
    import yaml

    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**MC, "env": {"name": "mountaincar", "bins": [41]}}))
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "env.bins: got [41], expected two values >= 3" in err[0]


def test_tempering_is_refused_on_a_control_task(car):
    family = make_reward_family("features", car.model())
    demos = car.agent_demonstrations(family.rewards(torch.tensor(W_TRUE)), n_trajectories=1, seed=0)
    problem = Problem(car.model(), family, demos, car.horizon, simulator=car.task)
    with pytest.raises(ValueError, match="^calibration: got 'tempering'"):
        get_method("kdbirl")({"inference": "svi"}).fit(problem, show_progress=False)


@pytest.mark.slow
def test_harness_run_end_to_end_and_report(tmp_path):
    from kdbirl.report import write_report

    cfg = parse_config(MC)
    results = harness.load_results(harness.run_experiment(cfg, tmp_path / "run", show_progress=False))
    entry = results["runs"][0]
    control = entry["control"]
    assert control["expert_trajectories"] == 2 and set(control["methods"]) == {"kdbirl", "avril", "birl"}
    for rec in control["methods"].values():
        assert np.isfinite(rec["return"]) and np.isfinite(rec["normalised"])
    assert control["certificate"]["states"] == len(entry["true_reward"])
    assert entry["true_params"] is not None and len(entry["true_params"]) == 4  # true: sample
    grid = entry["state_grid"]
    assert len(grid["node_state"]) == 11 * 11 and max(grid["node_state"]) == len(entry["true_reward"]) - 2
    report = write_report([results], tmp_path / "report", sections=("header", "comparison", "control")).read_text()
    assert "### Control task: apprentice return" in report and "apprentice_mc.png" in report
    assert (tmp_path / "report" / "figures" / "apprentice_mc.png").is_file()
    assert (tmp_path / "report" / "figures" / "compare_mc.png").is_file()  # reward maps over the state space


def test_expert_trajectories_on_gridworld_count_whole_trajectories():
    cfg = parse_config({"name": "g", "env": {"size": 4}, "reward": {"family": "linear", "true": [1.0, -1.0]},
                        "demos": {"expert_trajectories": 3}, "methods": {"kdbirl": {}}})
    inputs = harness.run_inputs(cfg, 0)
    assert len(inputs.expert) == 3 * 8 and inputs.expert.trajectory_ids.unique().tolist() == [0, 1, 2]
    with pytest.raises(ConfigError, match="^demos.expert_trajectories: got 2, expected it only with a simulated"):
        parse_config({**MC, "demos": {"expert_trajectories": 2, "expert": "clinicians"}})


def test_logged_observations_are_discretised_on_the_control_task(car, tmp_path):
    reward = make_reward_family("features", car.model()).rewards(torch.tensor(W_TRUE))
    demos = car.agent_demonstrations(reward, n_trajectories=2, seed=1)
    path = tmp_path / "logged.npz"
    np.savez(path, observations=demos.observations.numpy(), actions=demos.actions.numpy(),
             episode_ids=demos.trajectory_ids.numpy())
    cfg = parse_config({**MC, "env": {"name": "mountaincar", **COARSE}, "reward": {"family": "features"},
                        "demos": {"file": str(path)}})
    inputs = harness.run_inputs(cfg, 0)
    pairs = inputs.expert if inputs.heldout is None else concat_demonstrations([inputs.expert, inputs.heldout])
    assert torch.equal(pairs.states, demos.states) and torch.equal(pairs.observations, demos.observations)
    within = demos.next_actions >= 0
    assert torch.equal(pairs.next_observations[within], demos.next_observations[within])


def test_continuous_ckde_prefers_the_true_reward_to_its_opposite():
    """KD-BIRL's likelihood on continuous (observation, action) pairs of gymnasium's-reward experts."""
    from kdbirl.pipeline import KDBIRL

    car = MountainCar({"bins": [15, 15], "bias": True, "quadrature": 5})
    family = make_reward_family("features", car.model())
    truth = torch.tensor([0.0, 0.0, 0.0, 0.0, -1.0], dtype=torch.float64)
    demos = car.agent_demonstrations(family.rewards(truth), n_trajectories=3, seed=0)
    kd = KDBIRL(car.model(), family, training_rewards=60, training_pairs=3000, horizon=car.horizon,
                simulator=car.task, inference="svi", calibration="none", state_bandwidth=0.002)
    lik = kd.fit_likelihood(seed=0, show_progress=False)
    assert lik.input_dim == 3 and lik.num_training_rewards == 60 and lik.num_training_pairs == 3000
    lik.set_expert(car.task.encode(demos.observations, demos.actions))
    ll = lik(None, torch.stack([truth, -truth]))
    assert float(ll[0]) > float(ll[1]) + 100.0  # measured margins 900-1400 nats over training seeds 0-2


@pytest.mark.parametrize("method", ["npe", "nle"])
def test_sbi_methods_refuse_the_control_task_in_one_line_through_the_cli(tmp_path, capsys, method):
    """NPE/NLE simulate the tabular model's agents, whose pairs have no continuous states."""
    pytest.importorskip("sbi")
    import yaml

    path = tmp_path / "mc.yaml"
    path.write_text(yaml.safe_dump({**MC, "methods": {method: {}}}))
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"methods.{method}.simulator: got a control task with continuous observations" in err[0]
    assert not (tmp_path / "o" / "results.json").exists()


def test_maxent_runs_on_the_control_task_through_the_harness(tmp_path):
    """MaxEnt fits on the interpolation MDP (the pairs' node states), as BIRL does, and its
    point estimate's apprentice is scored in the continuous task."""
    car_cfg = {**MC, "env": {**MC["env"], "bins": [15, 15], "bias": True},
               "reward": {"family": "features", "true": [0.0, 0.0, 0.0, 0.0, -1.0]},
               "demos": {**MC["demos"], "expert_trajectories": 3}, "methods": {"maxent": {"max_iter": 100}}}
    results = harness.load_results(harness.run_experiment(parse_config(car_cfg), tmp_path / "run",
                                                          show_progress=False))
    entry = results["runs"][0]
    rec = entry["methods"]["maxent"]
    theta = rec["posterior_mean_params"]
    assert len(theta) == 5 and all(-1.0 <= x <= 1.0 for x in theta)
    assert rec["posterior_interval_params"][0] == rec["posterior_interval_params"][1] == theta  # one sample
    assert rec["metrics"]["coverage_90"] is None  # a point estimate has no credible region
    assert theta[4] < 0.0  # gymnasium's -1 per step: the bias the expert pays to reach the flag
    control = entry["control"]["methods"]["maxent"]
    assert np.isfinite(control["return"]) and np.isfinite(control["normalised"])
