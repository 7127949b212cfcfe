import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import kdbirl  # noqa: F401  (registers the environment)
from kdbirl.envs import ACTION_MOVES, GridworldEnv, gridworld_model, state_index


def test_registered_env_passes_gymnasium_checker():
    env = gym.make("kdbirl/Gridworld-v0", size=6)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.model.n_states == 36


@pytest.mark.parametrize("slip", [0.0, 0.1, 1.0])
def test_transition_rows_sum_to_one(slip):
    P = gridworld_model(5, slip=slip).transitions
    assert P.shape == (25, 5, 25)
    torch.testing.assert_close(P.sum(-1), torch.ones(25, 5, dtype=torch.float64))


def test_state_index_and_coords_agree():
    model = gridworld_model(4)
    for s in range(16):
        x, y = model.state_coords[s].long().tolist()
        assert state_index(x, y, 4) == s == x * 4 + y


def test_slip_zero_is_deterministic_and_moves_follow_action_order():
    model = gridworld_model(4)
    P = model.transitions
    assert ((P == 0) | (P == 1)).all()
    s = state_index(1, 1, 4)
    expected = [state_index(1 + dx, 1 + dy, 4) for dx, dy in ACTION_MOVES]
    assert [int(P[s, a].argmax()) for a in range(5)] == expected
    assert ACTION_MOVES == ((0, 0), (0, 1), (1, 0), (-1, 0), (0, -1))


def test_walls_clip():
    P = gridworld_model(3).transitions
    corner = state_index(0, 0, 3)
    assert P[corner, 3, corner] == 1.0  # left at x = 0 stays
    assert P[corner, 4, corner] == 1.0  # down at y = 0 stays
    top = state_index(2, 2, 3)
    assert P[top, 1, top] == 1.0 and P[top, 2, top] == 1.0


def test_slip_spreads_mass_uniformly_over_actions():
    P = gridworld_model(3, slip=0.5).transitions
    s = state_index(1, 1, 3)
    assert P[s, 1, state_index(1, 2, 3)] == pytest.approx(0.5 + 0.5 / 5)
    assert P[s, 1, state_index(2, 1, 3)] == pytest.approx(0.5 / 5)


def test_step_follows_model_and_truncates_at_horizon():
    env = GridworldEnv(3, horizon=2)
    s, _ = env.reset(seed=0)
    s2, r, term, trunc, _ = env.step(0)
    assert s2 == s and not term and not trunc
    _, _, _, trunc, _ = env.step(0)
    assert trunc


@pytest.mark.parametrize(
    "kwargs, name",
    [({"size": 1}, "size"), ({"size": 3, "slip": 1.5}, "slip"), ({"size": 3, "slip": -0.1}, "slip"),
     ({"size": 3, "gamma": 1.0}, "gamma"), ({"size": 3, "gamma": 0.0}, "gamma"), ({"size": 2.5}, "size")],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        gridworld_model(**kwargs)


def test_bad_reward_length_raises():
    with pytest.raises(ValueError, match="reward"):
        GridworldEnv(3, reward=np.zeros(4))
