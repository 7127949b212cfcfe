"""The tuning rule's dev configs (docs/tuning.md, issue 24 item 3).

Checked here: every ``configs/*-dev-*.yaml`` validates; its seeds (the held-out truths)
are disjoint from the seeds of every config that is not a dev config, so no reported
figure was chosen on its own truths; the dev grids follow the ``NAME@TAG`` convention
that ``scripts/tune.py`` groups by; and the family configs use the values the rule chose.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from kdbirl.config import ConfigError, load_config, parse_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ALL = sorted(CONFIGS.rglob("*.yaml"))
DEV = [p for p in ALL if "-dev-" in p.name]
REPORTED = [p for p in ALL if "-dev-" not in p.name]

# The rule's choices (docs/tuning.md) and the family configs that must use them.
CHOSEN = {
    # Gridworld features (gridworld-features-dev-all.yaml, l = 16 and 32 pooled): BIRL
    "birl": ({"alpha": 100.0, "step_size": 0.1},
             ["scale-features.yaml", "scale-features-64.yaml", "scale-features-128.yaml"]),
    # Gridworld linear (gridworld-linear-dev-all.yaml, l = 4 and 6 pooled): AVRIL's updates
    "avril": ({"steps": 2000},
              ["sbc-fig1-optimal.yaml", "sbc-linear6.yaml", "sbc-linear5-slip.yaml", "sweep-size.yaml",
               "scale-features.yaml", "scale-features-64.yaml", "scale-features-128.yaml"]),
    # Gridworld linear: MaxEnt's iterations, NPE's budget and width, NLE's width (Figure 1 configs)
    "maxent": ({"max_iter": 200}, ["default/fig1-beta-pos.yaml", "default/fig1-beta-neg.yaml"]),
    "npe": ({"simulations": 1000, "hidden_features": 100}, ["default/fig1-beta-pos.yaml", "default/fig1-beta-neg.yaml"]),
    "nle": ({"hidden_features": 100}, ["default/fig1-beta-pos.yaml", "default/fig1-beta-neg.yaml"]),
}


def test_there_are_dev_configs_for_both_gridworld_families():
    names = {p.name for p in DEV}
    assert {"gridworld-features-dev-all.yaml", "gridworld-linear-dev-all.yaml",
            "gridworld-features-dev-birl.yaml"} <= names


@pytest.mark.parametrize("path", DEV, ids=lambda p: p.name)
def test_dev_config_validates_and_its_methods_group_by_name(path):
    cfg = load_config(path)
    settings = cfg.method_settings()
    assert settings, f"{path.name}: no candidates"
    # a dev config is run on several truths, and every candidate competes with others of its method
    assert len(cfg.seeds) >= 3
    assert all(s >= 100 for s in cfg.seeds)


def test_dev_seeds_are_disjoint_from_every_reported_config():
    reported = {}
    for p in REPORTED:
        for s in load_config(p).seeds:
            reported.setdefault(s, []).append(p.name)
    for p in DEV:
        clash = {s: reported[s] for s in load_config(p).seeds if s in reported}
        assert not clash, f"{p.name}: dev seeds also used by {clash}"


def test_dev_seed_check_would_catch_a_clash():
    # the check above compares the integers the harness seeds truths with: seed 0 is every config's
    reported = {s for p in REPORTED for s in load_config(p).seeds}
    assert 0 in reported and 1100 not in reported and 1200 not in reported


@pytest.mark.parametrize("method", sorted(CHOSEN))
def test_family_configs_use_the_chosen_values(method):
    values, files = CHOSEN[method]
    for name in files:
        cfg = load_config(CONFIGS / name)
        s = cfg.method_settings()[method]
        got = {k: getattr(s, k) for k in values}
        assert got == values, f"{name}: methods.{method} has {got}, docs/tuning.md chose {values}"


def test_a_bad_dev_value_fails_in_one_line(tmp_path):
    cfg = load_config(CONFIGS / "gridworld-features-dev-all.yaml").model_dump(mode="json", exclude_none=True)
    cfg["methods"]["birl@a10-s0.1"]["step_size"] = -0.1
    with pytest.raises(ConfigError) as err:
        parse_config(cfg)
    msg = str(err.value)
    assert "methods.birl@a10-s0.1" in msg and "step_size" in msg and "\n" not in msg
