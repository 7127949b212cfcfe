"""The YAML config (kdbirl.config.load_config / parse_config) under random trees of keys and
values around the schema: a valid config mutated at known and unknown paths, and raw text."""
from __future__ import annotations

import copy
import math
import tempfile
from pathlib import Path

import yaml
from hypothesis import given
from hypothesis import strategies as st

from kdbirl.config import ExperimentConfig, load_config, parse_config

BASE = {
    "name": "fuzz",
    "seeds": [0, 1],
    "env": {"name": "gridworld", "size": 4, "gamma": 0.9},
    "reward": {"family": "linear", "true": [-1.0, 1.0]},
    "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
    "methods": {"kdbirl": {"inference": "grid", "grid_resolution": 11}, "birl": {}, "avril": {}},
    "metrics": {"posterior_evd_samples": 100},
    "show_progress": False,
}
PATHS = [
    ("name",), ("seeds",), ("seeds", 0), ("env",), ("env", "name"), ("env", "size"), ("env", "gamma"),
    ("env", "horizon"), ("env", "slip"), ("env", "restrict"), ("reward",), ("reward", "family"), ("reward", "true"),
    ("reward", "target"), ("reward", "features"), ("reward", "features", "kind"), ("reward", "features", "count"),
    ("reward", "features", "width"), ("reward", "prior"), ("reward", "prior", "low"), ("reward", "prior", "high"),
    ("demos",), ("demos", "expert_pairs"), ("demos", "agent"), ("demos", "alpha"), ("demos", "training_pairs"),
    ("demos", "training_rewards"), ("demos", "file"), ("demos", "minari"), ("demos", "expert"),
    ("demos", "expert_trajectories"), ("methods",), ("methods", "kdbirl"), ("methods", "kdbirl", "inference"),
    ("methods", "kdbirl", "state_bandwidth"), ("methods", "kdbirl", "reward_bandwidth"),
    ("methods", "kdbirl", "num_samples"), ("methods", "kdbirl", "grid_resolution"), ("methods", "kdbirl@x"),
    ("methods", "birl", "num_samples"), ("methods", "birl", "alpha"), ("methods", "avril", "steps"),
    ("metrics",), ("metrics", "posterior_evd_samples"), ("metrics", "posterior_evd_rel_se"), ("sweep",),
    ("sweep", "key"), ("sweep", "values"), ("show_progress",),
    # the blocks and settings later issues added: decisions, the exact reference, the conditional
    # likelihood, and the peers (MaxEnt; NPE/NLE validate without the sbi extra)
    ("metrics", "reference"), ("metrics", "reference_resolution"), ("metrics", "reference_chains"),
    ("metrics", "reference_draws"), ("methods", "kdbirl", "likelihood"),
    ("methods", "kdbirl", "repeats"), ("methods", "kdbirl", "calibration"), ("methods", "maxent"),
    ("methods", "maxent", "lr"), ("methods", "npe"), ("methods", "npe", "simulations"), ("methods", "nle"),
    ("decisions",), ("decisions", "alpha"), ("decisions", "lam"), ("decisions", "delta"), ("decisions", "baseline"),
    ("decisions", "query_rounds"), ("decisions", "query_k"), ("decisions", "query_criterion"),
    ("decisions", "samples"),
]
WORDS = ["gridworld", "sepsis", "mountaincar", "linear", "features", "nonparametric", "sample", "rbf", "coords",
         "optimal", "boltzmann", "auto", "grid", "nuts", "smc", "svi", "chees", "silverman", "scott", "env.size",
         "demos.expert_pairs", "env.slip", "clinicians", "", " ", "true", "null", "NaN", "kdbirl", "x@y", "..",
         "a.csv", "../x", "\x00", "é", "1e400", "joint", "conditional", "once", "count", "exact", "none",
         "tempering", "expert", "uniform", "action_entropy", "value_of_information"]

scalars = (st.none() | st.booleans() | st.integers(min_value=-2**70, max_value=2**70)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6) | st.sampled_from(WORDS))
keys = st.sampled_from(sorted({p[-1] for p in PATHS if isinstance(p[-1], str)} | {"unknown"})) | st.text(max_size=5)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=3),
                      max_leaves=8)
mutation = st.tuples(st.sampled_from(PATHS) | st.lists(keys, min_size=1, max_size=3).map(tuple),
                     st.sampled_from(["set", "set", "delete"]), values)


def mutate(data: dict, path: tuple, action: str, value) -> None:
    node = data
    for key in path[:-1]:
        if isinstance(node, dict):
            node = node.setdefault(key, {})
        elif isinstance(node, list) and isinstance(key, int) and key < len(node):
            node = node[key]
        else:
            return
    last = path[-1]
    if isinstance(node, dict):
        if action == "delete":
            node.pop(last, None)
        else:
            node[last] = value
    elif isinstance(node, list) and isinstance(last, int) and last < len(node):
        node[last] = value


def check_config(result) -> None:
    if isinstance(result, ExperimentConfig):  # what validates is usable as it says
        assert result.seeds and all(type(s) is int for s in result.seeds)
        assert result.methods
        assert all(math.isfinite(v) for v in (result.sweep.values if result.sweep else []))


@given(st.lists(mutation, min_size=1, max_size=4))
def test_mutated_configs_validate_or_name_the_key(boundary, mutations):
    data = copy.deepcopy(BASE)
    for path, action, value in mutations:
        mutate(data, path, action, value)
    check_config(boundary(parse_config, data))
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "c.yaml"
        path.write_text(yaml.safe_dump(data, allow_unicode=True), encoding="utf-8")
        check_config(boundary(load_config, path))
        assert [p.name for p in Path(folder).iterdir()] == ["c.yaml"]  # nothing written beside it


@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode)
       | st.sampled_from([b"name: [x\n", b"a: &a [*a]\n", b"!!python/object:os.system {}\n", b"- 1\n- 2\n",
                          b"name: x\nname: y\n", b"\xef\xbb\xbfname: x\n", b"\xff\xfe", b"{a: 1, a: 2}"]))
def test_raw_yaml_text_validates_or_names_the_key(boundary, raw):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "c.yaml"
        path.write_bytes(raw)
        check_config(boundary(load_config, path))
