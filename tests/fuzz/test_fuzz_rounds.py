"""KD-BIRL's second-round settings (``rounds``, ``truncation_mass``, ``second_round_rewards``,
``second_round_bandwidth``, ``second_round_calibration``) at the config boundary and at the truncation rules' own inputs."""
from __future__ import annotations

import copy
import math

import torch
from hypothesis import given
from hypothesis import strategies as st

from kdbirl.config import ExperimentConfig, parse_config
from kdbirl.likelihood.truncation import hpd_threshold, neighbour_bandwidth
from kdbirl.pipeline import KDBIRLSettings

BASE = {
    "name": "fuzz-rounds",
    "seeds": [0],
    "env": {"name": "gridworld", "size": 4, "gamma": 0.9},
    "reward": {"family": "linear", "true": [-1.0, 1.0]},
    "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
    "methods": {"kdbirl": {"inference": "grid", "grid_resolution": 11}},
    "show_progress": False,
}
KEYS = ["rounds", "truncation_mass", "second_round_rewards", "second_round_bandwidth", "second_round_calibration"]
values = (st.none() | st.booleans() | st.integers(min_value=-5, max_value=2**70)
          | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6)
          | st.sampled_from(["neighbours", "keep", "prior", "region", "1", "2", "0.5", "1e-3", "nan", "inf", ""])
          | st.lists(st.integers(), max_size=2))


@given(st.dictionaries(st.sampled_from(KEYS), values, min_size=1, max_size=4))
def test_round_settings_validate_or_name_the_key(boundary, settings):
    data = copy.deepcopy(BASE)
    data["methods"]["kdbirl"].update(settings)
    result = boundary(parse_config, data)
    if isinstance(result, ExperimentConfig):  # what validates is what the settings promise
        s = KDBIRLSettings(**result.methods["kdbirl"])
        assert s.rounds in (1, 2)
        assert 0.0 < s.truncation_mass < 1.0
        assert s.second_round_rewards is None or (type(s.second_round_rewards) is int and s.second_round_rewards >= 1)
        bw = s.second_round_bandwidth
        assert bw in ("neighbours", "keep") or (isinstance(bw, float) and math.isfinite(bw) and bw > 0)
        assert s.second_round_calibration in ("prior", "region")
    else:
        assert str(result).startswith("methods.kdbirl."), str(result)


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=1, max_size=8),
       st.floats(allow_nan=True, allow_infinity=True) | st.integers(-2, 2) | st.text(max_size=3))
def test_hpd_threshold_returns_a_point_or_names_the_field(boundary, log_density, mass):
    ld = torch.tensor(log_density, dtype=torch.float64)
    result = boundary(hpd_threshold, ld.nan_to_num(nan=-math.inf), None, mass)
    if not isinstance(result, ValueError):
        finite = ld.nan_to_num(nan=-math.inf)
        assert result == -math.inf or result in finite.tolist()
        inside = (finite >= result) & torch.isfinite(finite)
        assert result == -math.inf or float(inside.double().sum()) >= mass * float(torch.isfinite(finite).sum()) - 1e-9


@given(st.floats(min_value=1e-8, max_value=10.0), st.integers(1, 30), st.integers(0, 2**16))
def test_neighbour_bandwidth_is_positive_and_never_wider(boundary, bandwidth, k2, seed):
    gen = torch.Generator().manual_seed(seed)
    first = torch.rand(20, 2, dtype=torch.float64, generator=gen) * 2 - 1
    second = torch.rand(k2, 2, dtype=torch.float64, generator=gen) * 0.2 + 0.5
    h = boundary(neighbour_bandwidth, first, second, bandwidth, "cosine")
    assert 0.0 < h <= bandwidth
