import pytest
import torch

from kdbirl.envs import gridworld_model
from kdbirl.rewards import LinearReward, NonparametricReward, make_reward_family


def test_linear_reward_is_beta_dot_coordinates():
    model = gridworld_model(4)
    fam = LinearReward(model)
    r = fam.rewards(torch.tensor([[-1.0, 1.0]], dtype=torch.float64))
    assert r.shape == (1, 16)
    s = 0 * 4 + 3  # (x=0, y=3), the target corner
    assert r[0, s] == 3.0 and r[0].argmax() == s
    assert fam.dim == 2 and fam.low.tolist() == [-1, -1]


def test_nonparametric_prior_box_and_identity_map():
    fam = NonparametricReward(16)
    th = fam.sample_prior(5, generator=torch.Generator().manual_seed(0))
    assert th.shape == (5, 16) and (th >= 0).all() and (th <= 1).all()
    torch.testing.assert_close(fam.rewards(th), th)


def test_parameter_batch_of_wrong_width_raises():
    fam = LinearReward(gridworld_model(3))
    with pytest.raises(ValueError, match="theta"):
        fam.rewards(torch.zeros(4, 3))


def test_unknown_family_and_bad_box_raise():
    model = gridworld_model(3)
    with pytest.raises(ValueError, match="reward.family"):
        make_reward_family("quadratic", model)
    with pytest.raises(ValueError, match="prior"):
        make_reward_family("linear", model, low=1.0, high=-1.0)
