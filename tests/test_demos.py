import pytest
import torch

from kdbirl.demos import (
    Demonstrations, TrainingSet, encode_pairs, expert_demonstrations, rollout, state_occupancy, training_set,
)
from kdbirl.envs import gridworld_model
from kdbirl.mdp.planning import optimal_action_mask, value_iteration
from kdbirl.rewards import LinearReward, NonparametricReward


@pytest.fixture
def model():
    return gridworld_model(4)


def _goal(model, s=15):
    r = torch.zeros(model.n_states, dtype=torch.float64)
    r[s] = 1.0
    return r


def test_expert_pairs_are_optimal_and_chained(model):
    r = _goal(model)
    demos = expert_demonstrations(model, r, 30, horizon=8, seed=0)
    assert len(demos) == 30
    mask = optimal_action_mask(value_iteration(model, r).q_values)
    assert mask[demos.states, demos.actions].all()
    P = model.transitions
    assert (P[demos.states, demos.actions, demos.next_states] == 1).all()
    same = demos.trajectory_ids[1:] == demos.trajectory_ids[:-1]
    assert (demos.next_actions[:-1][same] == demos.actions[1:][same]).all()
    assert (demos.next_actions[:-1][~same] == -1).all()


def test_same_seed_gives_identical_datasets(model):
    fam = LinearReward(model)
    a = training_set(model, fam, 20, 200, horizon=5, seed=3, show_progress=False)
    b = training_set(model, fam, 20, 200, horizon=5, seed=3, show_progress=False)
    c = training_set(model, fam, 20, 200, horizon=5, seed=4, show_progress=False)
    for k in ("states", "actions", "next_states", "next_actions", "trajectory_ids"):
        assert torch.equal(getattr(a.pairs, k), getattr(b.pairs, k))
    assert torch.equal(a.reward_params, b.reward_params)
    assert not torch.equal(a.reward_params, c.reward_params)


def test_training_set_sizes_and_reward_shares(model):
    ts = training_set(model, NonparametricReward(16), 7, 100, horizon=8, seed=0, show_progress=False)
    assert len(ts) == 100
    counts = torch.bincount(ts.reward_index, minlength=7)
    assert counts.max() - counts.min() <= 1
    mask = optimal_action_mask(value_iteration(model, ts.rewards).q_values)
    assert mask[ts.reward_index, ts.pairs.states, ts.pairs.actions].all()


def test_rollout_covers_start_distribution(model):
    pol = torch.full((16, 5), 0.2, dtype=torch.float64)
    trajs, owner = rollout(model, pol, 400, 3, seed=0)
    assert trajs.states.shape == (400, 4) and owner.shape == (400,)
    assert torch.bincount(trajs.states[:, 0], minlength=16).min() > 5


def test_start_draws_equal_the_per_row_inverse_cdf():
    """rollout's start states (one CDF, a binary search) are the draws of the per-row inverse CDF."""
    from kdbirl.demos import _sample, _sample_one

    for seed in range(10):
        g = torch.Generator().manual_seed(seed)
        start = torch.rand(40, generator=g, dtype=torch.float64) ** 3
        start[torch.rand(40, generator=g) < 0.4] = 0.0  # zero-probability states are never drawn
        start[-3:] = 0.0 if seed % 2 else start[-3:]
        start = start / start.sum()
        got = _sample_one(start, 2000, torch.Generator().manual_seed(seed))
        assert torch.equal(got, _sample(start.expand(2000, 40), torch.Generator().manual_seed(seed)))
        assert bool((start[got] > 0).all())


@pytest.mark.parametrize("value", [float("inf"), float("-inf"), float("nan"), -0.5])
def test_rollout_rejects_one_bad_entry(model, value):
    """One entry: infinite, NaN, or negative with its row still summing to one."""
    pol = torch.full((3, 16, 5), 0.2, dtype=torch.float64)
    pol[2, 7, 1] = value
    if value == -0.5:
        pol[2, 7, 2] = 0.9
    with pytest.raises(ValueError, match="policies: got rows that are not probability distributions"):
        rollout(model, pol, 2, 2)


def test_encodings(model):
    states = torch.tensor([0, 7])
    actions = torch.tensor([1, 3])
    x = encode_pairs(model, states, actions)
    torch.testing.assert_close(x, torch.tensor([[0, 0, 0, 1], [1, 3, -1, 0]], dtype=torch.float64))
    oh = encode_pairs(model, states, actions, "onehot")
    assert oh.shape == (2, 21) and oh.sum().item() == 4 and oh[1, 7] == 1 and oh[1, 16 + 3] == 1
    with pytest.raises(ValueError, match="encoding"):
        encode_pairs(model, states, actions, "pixels")


def test_state_occupancy_sums_to_one(model):
    demos = expert_demonstrations(model, _goal(model), 30, horizon=8, seed=1)
    occ = state_occupancy(demos, 16)
    assert occ.sum().item() == pytest.approx(1.0) and occ[15] > 0


def test_save_then_load_is_exact(model, tmp_path):
    ts = training_set(model, LinearReward(model), 10, 100, horizon=5, seed=0, show_progress=False)
    ts.save(tmp_path / "train.safetensors")
    back = TrainingSet.load(tmp_path / "train.safetensors", model)
    assert torch.equal(back.reward_params, ts.reward_params) and torch.equal(back.reward_index, ts.reward_index)
    assert torch.equal(back.pairs.states, ts.pairs.states)
    demos = ts.pairs
    demos.save(tmp_path / "d.safetensors")
    assert torch.equal(Demonstrations.load(tmp_path / "d.safetensors").next_actions, demos.next_actions)
    assert not list(tmp_path.glob("*.tmp"))


def test_truncated_corrupted_or_wrong_version_file_raises(model, tmp_path):
    from kdbirl import io
    demos = expert_demonstrations(model, _goal(model), 30, horizon=8, seed=0)
    path = tmp_path / "d.safetensors"
    demos.save(path)
    raw = path.read_bytes()
    (tmp_path / "trunc.safetensors").write_bytes(raw[: len(raw) - 10])
    with pytest.raises(ValueError, match="truncated"):
        Demonstrations.load(tmp_path / "trunc.safetensors")
    bad = bytearray(raw)
    bad[-3] ^= 0xFF
    (tmp_path / "bad.safetensors").write_bytes(bytes(bad))
    with pytest.raises(ValueError, match="corrupted"):
        Demonstrations.load(tmp_path / "bad.safetensors")
    io.save_tensors(tmp_path / "v2.safetensors", demos.to_tensors(), kind="demonstrations", version=2)
    with pytest.raises(ValueError, match="version"):
        Demonstrations.load(tmp_path / "v2.safetensors")
    with pytest.raises(ValueError, match="kind"):
        TrainingSet.load(path, model)


@pytest.mark.parametrize("seed", [1.5, "0", None, -1, True])
def test_seed_that_is_not_a_nonnegative_integer_raises(model, seed):
    with pytest.raises(ValueError, match="seed"):
        expert_demonstrations(model, _goal(model), 5, horizon=3, seed=seed)


def test_demonstrations_validate_ranges():
    d = Demonstrations(torch.tensor([0, 20]), torch.tensor([0, 1]), torch.tensor([0, 1]),
                       torch.tensor([1, -1]), torch.tensor([0, 0]))
    with pytest.raises(ValueError, match="states"):
        d.validate_for(16, 5)
    with pytest.raises(ValueError, match="actions"):
        Demonstrations(torch.tensor([0]), torch.tensor([0.5]), torch.tensor([0]), torch.tensor([0]), torch.tensor([0]))
    with pytest.raises(ValueError, match="next_states"):
        Demonstrations(torch.tensor([0, 1]), torch.tensor([0, 1]), torch.tensor([0]), torch.tensor([0, 0]), torch.tensor([0, 0]))
