"""The Minari reader on datasets written here by Minari itself (extra kdbirl[minari]).

Each test writes its datasets under a temporary ``MINARI_DATASETS_PATH``: nothing is
downloaded and no dataset outside the test is read.
"""
import numpy as np
import pytest
import torch

minari = pytest.importorskip("minari")
# Minari asks for an email, a description and an evaluation env for longevity; tests have none
pytestmark = pytest.mark.filterwarnings("ignore:.*is set to None:UserWarning")
gym = pytest.importorskip("gymnasium")

import kdbirl  # noqa: E402,F401  (registers kdbirl/Gridworld-v0)
from kdbirl.demos_io import load_minari  # noqa: E402


@pytest.fixture
def datasets(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def _collect(env_id, dataset_id, episodes, policy, seed=0, **env_kwargs):
    """Roll ``policy(obs, rng)`` out on the gymnasium env for ``episodes`` episodes and store
    them with Minari's ``create_dataset_from_buffers`` (Minari's ``DataCollector`` needs jax,
    its ``minari[create]`` extra, to append steps; the stored dataset is the same). Also
    return what was seen, as ``[(observations, actions)]`` per episode."""
    from minari.data_collector import EpisodeBuffer

    env = gym.make(env_id, **env_kwargs)
    rng = np.random.default_rng(seed)
    seen, buffers = [], []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        while True:
            a = policy(obs, rng)
            obs, r, terminated, truncated, _ = env.step(a)
            observations.append(obs)
            actions.append(a)
            rewards.append(r)
            terms.append(terminated)
            truncs.append(truncated)
            if terminated or truncated:
                break
        seen.append((np.asarray(observations), np.asarray(actions)))
        buffers.append(EpisodeBuffer(id=e, seed=seed + e, observations=np.asarray(observations),
                                     actions=np.asarray(actions), rewards=rewards, terminations=terms,
                                     truncations=truncs))
    minari.create_dataset_from_buffers(dataset_id, buffers, env=env, algorithm_name="scripted",
                                       author="kdbirl tests")
    env.close()
    return seen


def test_gridworld_dataset_round_trips_as_states(datasets):
    seen = _collect("kdbirl/Gridworld-v0", "kdbirl/gridworld/random-v0", 3,
                    lambda obs, rng: int(rng.integers(5)), size=4, horizon=7)
    logged = load_minari("kdbirl/gridworld/random-v0", n_states=16, n_actions=5)
    assert logged.observations is None and logged.states is not None
    assert torch.equal(logged.states, torch.as_tensor(np.concatenate([o[:-1] for o, _ in seen])))
    assert torch.equal(logged.next_states, torch.as_tensor(np.concatenate([o[1:] for o, _ in seen])))
    assert torch.equal(logged.actions, torch.as_tensor(np.concatenate([a for _, a in seen])))
    assert logged.episode_ids.tolist() == sum(([e] * len(a) for e, (_, a) in enumerate(seen)), [])
    pairs = logged.to_demonstrations(16, 5)
    assert len(pairs) == 21 and len(pairs.quadruples()) == 18  # 7 steps, 6 within-episode quadruples each
    # the model must hold the dataset's states and actions: each bound names the first bad row
    with pytest.raises(ValueError, match=r"actions: got 4 at row \d+ of minari:kdbirl/gridworld/random-v0, "
                                         r"expected an action in \[0, 4\)"):
        load_minari("kdbirl/gridworld/random-v0", n_actions=4)
    with pytest.raises(ValueError, match=r"states: got \d+ at row \d+ .*expected a state of the model in \[0, 2\)"):
        load_minari("kdbirl/gridworld/random-v0", n_states=2)


def test_continuous_observations_round_trip_and_their_width_is_checked(datasets):
    seen = _collect("CartPole-v1", "cartpole/left-right-v0", 2, lambda obs, rng: int(obs[2] > 0))
    logged = load_minari("cartpole/left-right-v0", n_actions=2, obs_dim=4)
    assert logged.states is None and logged.observations.shape == (sum(len(a) for _, a in seen), 4)
    assert torch.allclose(logged.observations, torch.as_tensor(np.concatenate([o[:-1] for o, _ in seen]),
                                                               dtype=torch.float64))
    assert torch.allclose(logged.next_observations[-1], torch.as_tensor(seen[-1][0][-1], dtype=torch.float64))
    assert logged.episode_ids.unique().tolist() == [0, 1]
    with pytest.raises(ValueError, match="observations: got 4 columns .* expected 3"):
        load_minari("cartpole/left-right-v0", obs_dim=3)


def test_missing_datasets_and_continuous_actions_are_one_value_error(datasets):
    with pytest.raises(ValueError, match=r"demos.minari: got 'nobody/nothing-v0', expected a locally stored"):
        load_minari("nobody/nothing-v0")
    _collect("Pendulum-v1", "pendulum/zero-v0", 1, lambda obs, rng: np.zeros(1, dtype=np.float32),
             max_episode_steps=5)
    with pytest.raises(ValueError, match=r"actions: got the action space Box.* expected a Discrete one"):
        load_minari("pendulum/zero-v0")


CONFIG = """
name: logged-minari
seeds: [0]
env: {{size: 4, horizon: 7}}
reward: {{family: linear, true: [1.0, -1.0]}}
demos: {{minari: {dataset}, training_pairs: 200, training_rewards: 20}}
methods:
  kdbirl: {{inference: grid, grid_resolution: 21}}
show_progress: false
"""


def test_config_demos_minari_runs_and_a_bad_dataset_exits_2(datasets, tmp_path, capsys):
    from kdbirl.cli import main
    from kdbirl.config import ConfigError, parse_config

    # the expert: greedy for R = x - y on the 4 x 4 grid (right or down, else stay)
    seen = _collect("kdbirl/Gridworld-v0", "kdbirl/gridworld/greedy-v0", 4,
                    lambda obs, rng: 2 if obs // 4 < 3 else (4 if obs % 4 > 0 else 0), size=4, horizon=7)
    cfg = tmp_path / "minari.yaml"
    cfg.write_text(CONFIG.format(dataset="kdbirl/gridworld/greedy-v0"))
    assert main(["run", str(cfg), "--out", str(tmp_path / "out")]) == 0
    import json

    run = json.loads((tmp_path / "out" / "results.json").read_text())["runs"][0]
    assert [s for s, _ in run["expert_pairs"]] == np.concatenate([o[:-1] for o, _ in seen]).tolist()
    # the posterior finds the direction (1, -1): the moves right and down hold for any direction of that
    # quadrant, and the stays at its corner count once (repeats: once, the optimal agent's default)
    assert run["methods"]["kdbirl"]["metrics"]["cosine"] > 0.85

    _collect("CartPole-v1", "cartpole/short-v0", 1, lambda obs, rng: 0)
    cfg.write_text(CONFIG.format(dataset="cartpole/short-v0"))
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(tmp_path / "out2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "states: got observations only in minari:cartpole/short-v0" in err[0]
    with pytest.raises(ConfigError, match="demos.minari: got 'a/b-v0', expected one expert source"):
        parse_config({"name": "x", "reward": {"family": "linear"}, "methods": {"kdbirl": {}},
                      "demos": {"file": str(cfg), "minari": "a/b-v0"}})
