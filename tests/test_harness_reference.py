"""``metrics.reference: exact``: the harness's exact reference posterior (issue 27)."""
from __future__ import annotations

import pytest

from kdbirl import harness
from kdbirl.config import parse_config


def config(**metrics):
    return parse_config({
        "name": "ref", "seeds": [0], "env": {"size": 4, "horizon": 8},
        "reward": {"family": "linear", "true": [-1.0, 1.0]},
        "demos": {"expert_pairs": 30, "training_pairs": 300, "training_rewards": 30},
        "methods": {"kdbirl@grid": {"inference": "grid", "grid_resolution": 41, "calibration_sims": 20,
                                    "calibration_points": 256},
                    "kdbirl@cond": {"inference": "grid", "grid_resolution": 41, "calibration": "none",
                                    "likelihood": "conditional"}},
        "metrics": metrics, "show_progress": False,
    })


def test_exact_reference_is_recorded_per_run_and_method() -> None:
    run = harness.run_one(config(reference="exact", reference_resolution=41), 0, show_progress=False)
    ref = run["reference"]
    assert ref["method"] == "exact" and ref["grid_resolution"] == 41 and 0 < ref["support_points"] <= 41 * 41
    assert 0.0 <= ref["nevd"] < 1.0 and len(ref["posterior_mean_params"]) == 2
    for key in ("kdbirl@grid", "kdbirl@cond"):
        m = run["methods"][key]["metrics"]
        assert m["w1_exact_params"] > 0.0 and m["w1_exact_rewards"] > 0.0
        assert m["nevd_minus_exact"] == pytest.approx(m["nevd"] - ref["nevd"])
    assert run["methods"]["kdbirl@cond"]["diagnostics"]["likelihood"] == "conditional"
    assert run["methods"]["kdbirl@grid"]["diagnostics"]["likelihood"] == "joint"  # the default
    assert run["truth_on_prior_boundary"] is True  # beta = [-1, 1] is the box's corner
    assert 0.0 <= run["methods"]["kdbirl@grid"]["metrics"]["coverage_90_up_to_scale"] <= 1.0  # linear: up to scale


def test_truth_on_the_prior_boundary() -> None:
    import torch

    from kdbirl.envs.gridworld import gridworld_model
    from kdbirl.rewards import LinearReward, NonparametricReward

    linear, nonparametric = LinearReward(gridworld_model(3)), NonparametricReward(4)
    assert harness._truth_on_boundary(linear, torch.tensor([-1.0, 1.0])) is True
    assert harness._truth_on_boundary(linear, [0.5, 1.0]) is True  # one face is enough
    assert harness._truth_on_boundary(linear, [0.5, -0.2]) is False
    assert harness._truth_on_boundary(nonparametric, [0.0, 0.0, 1.0, 0.0]) is True  # Figure 3's vertex
    assert harness._truth_on_boundary(nonparametric, [0.1, 0.5, 0.9, 0.3]) is False
    assert harness._truth_on_boundary(linear, None) is None


def test_reference_is_off_by_default_and_validated() -> None:
    assert config().metrics.reference == "none"
    with pytest.raises(Exception, match="reference"):
        config(reference="approximate")
