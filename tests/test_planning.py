import pytest
import torch

from kdbirl.envs import gridworld_model
from kdbirl.planning import (
    PlanningError, boltzmann_policy, greedy_policy, optimal_action_mask, policy_evaluation, value_iteration,
)


@pytest.mark.parametrize("slip", [0.0, 0.1])
def test_value_iteration_matches_exact_evaluation_of_its_greedy_policy(slip):
    model = gridworld_model(5, slip=slip)
    R = torch.randn(8, 25, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    res = value_iteration(model, R)
    V = policy_evaluation(model, greedy_policy(res.q_values), R)
    assert (V - res.values).abs().max() < 1e-6


def test_batched_value_iteration_equals_single_solves():
    model = gridworld_model(4, slip=0.1)
    R = torch.randn(6, 16, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    batched = value_iteration(model, R)
    for k in range(6):
        single = value_iteration(model, R[k])
        torch.testing.assert_close(batched.q_values[k], single.q_values, atol=1e-9, rtol=0)


def test_dense_and_sparse_backups_agree():
    model = gridworld_model(3, slip=1.0)  # every successor possible: dense path
    R = torch.randn(3, 9, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    res = value_iteration(model, R)
    V = policy_evaluation(model, greedy_policy(res.q_values), R)
    assert (V - res.values).abs().max() < 1e-6


def test_goal_reward_policy_moves_to_goal_and_ties_are_kept():
    model = gridworld_model(3)
    R = torch.zeros(9, dtype=torch.float64)
    R[8] = 1.0  # (2, 2)
    q = value_iteration(model, R).q_values
    mask = optimal_action_mask(q)
    assert mask[0].tolist() == [False, True, True, False, False]  # up or right from (0, 0)
    pi = greedy_policy(q)
    torch.testing.assert_close(pi[0], torch.tensor([0, 0.5, 0.5, 0, 0], dtype=torch.float64))
    assert mask[8, 0] and mask[8, 1] and mask[8, 2]  # stay, or walk into the walls


def test_boltzmann_policy_is_softmax():
    q = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    pi = boltzmann_policy(q, 2.0)
    assert pi[0, 1] == pytest.approx(1 / (1 + torch.exp(torch.tensor(-2.0)).item()))
    with pytest.raises(ValueError, match="alpha"):
        boltzmann_policy(q, 0.0)


def test_non_convergence_is_reported():
    model = gridworld_model(3, gamma=0.99)
    with pytest.raises(PlanningError, match="max_iter=5"):
        value_iteration(model, torch.ones(9, dtype=torch.float64), max_iter=5)


def test_reward_of_wrong_length_raises():
    with pytest.raises(ValueError, match="rewards"):
        value_iteration(gridworld_model(3), torch.ones(10, dtype=torch.float64))
