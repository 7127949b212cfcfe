from pathlib import Path

import pytest

from kdbirl.config import ConfigError, load_config, parse_config

CONFIGS = sorted(Path(__file__).resolve().parents[1].joinpath("configs").rglob("*.yaml"))

BASE = {"name": "t", "reward": {"family": "linear", "true": [-1.0, 1.0]}, "methods": {"kdbirl": {}}}


def _with(**changes):
    cfg = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BASE.items()}
    cfg.update(changes)
    return cfg


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_validate(path):
    cfg = load_config(path)
    assert cfg.methods and cfg.seeds


def test_every_method_setting_has_a_default():
    cfg = parse_config(_with(methods={"kdbirl": {}, "avril": {}, "birl": {}}))
    settings = cfg.method_settings()
    assert settings["kdbirl"].inference == "smc" and settings["kdbirl"].state_bandwidth == 0.03
    assert set(settings) == {"kdbirl", "avril", "birl"}


def test_true_key_is_read_as_text_from_yaml(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("name: t\nreward: {family: linear, true: [-1.0, 1.0]}\nmethods: {avril: {}}\n")
    assert load_config(path).reward.true == [-1.0, 1.0]


def test_labelled_method_keys_share_a_method():
    cfg = parse_config(_with(methods={"kdbirl": {}, "kdbirl@grid": {"inference": "grid"}}))
    assert cfg.method_settings()["kdbirl@grid"].inference == "grid"


@pytest.mark.parametrize(
    "changes, key, value",
    [
        ({"env": {"sizee": 4}}, "env.sizee", None),
        ({"env": {"size": 1}}, "env.size", "1"),
        ({"env": {"gamma": 1.0}}, "env.gamma", "1.0"),
        ({"methods": {"kdbirl": {"inference": "magic"}}}, "methods.kdbirl.inference", "'magic'"),
        ({"methods": {"kdbirl": {"state_bandwidth": -1.0}}}, "methods.kdbirl.state_bandwidth", "-1.0"),
        ({"methods": {"birl": {"alpha": 0}}}, "methods.birl.alpha", "0"),
        ({"methods": {"avril": {"stepz": 3}}}, "methods.avril.stepz", "3"),
        ({"methods": {"magic": {}}}, "methods.magic", None),
        ({"reward": {"family": "linear", "true": [1.0, 2.0, 3.0]}}, "reward.true", None),
        ({"reward": {"family": "nonparametric", "target": [4, 0]}}, "reward.target", None),
        ({"reward": {"family": "linear"}}, "reward.true", None),
        ({"seeds": [0, 0]}, "seeds", None),
        ({"demos": {"expert_pairs": 0}}, "demos.expert_pairs", "0"),
        ({"metrics": {"posterior_evd_rel_se": 0.0}}, "metrics.posterior_evd_rel_se", "0.0"),
    ],
)
def test_invalid_configs_name_key_value_and_expectation(changes, key, value):
    with pytest.raises(ConfigError) as info:
        parse_config(_with(**changes))
    msg = str(info.value)
    assert msg.startswith(f"{key}: got"), msg
    assert "expected" in msg
    if value is not None:
        assert f"got {value}," in msg


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="config: got .* expected an existing YAML file"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="valid YAML"):
        load_config(bad)
    bad.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(bad)


def test_sweep_value_is_applied_and_validated():
    cfg = parse_config(_with(sweep={"key": "env.size", "values": [3, 5]}))
    assert cfg.with_sweep_value(5).env.size == 5
    with pytest.raises(ConfigError, match="env.size"):
        parse_config(_with(sweep={"key": "env.size", "values": [1]}))
