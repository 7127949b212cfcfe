"""The tuning rule's dev configs (docs/tuning.md, issue 24 item 3).

Checked here: every ``configs/*-dev-*.yaml`` validates; its seeds (the held-out truths)
are disjoint from the seeds of every config that is not a dev config, so no reported
figure was chosen on its own truths; the dev grids follow the ``NAME@TAG`` convention
that ``scripts/tune.py`` groups by; the family configs use the values the rule chose; and the
rule itself (``scripts/tune.py``'s ``summarise``) on made-up tables, examples and properties.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from kdbirl.config import ConfigError, load_config, parse_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ALL = sorted(CONFIGS.rglob("*.yaml"))
DEV = [p for p in ALL if "-dev-" in p.name]
REPORTED = [p for p in ALL if "-dev-" not in p.name]

# The SBC problems re-run with every method at its tuned default (issue 24, item 5): each has a
# `-peers` config beside the KD-BIRL acceptance config it shares its problem and seed with.
SBC_PROBLEMS = ["sbc-fig1-optimal", "sbc-fig1-boltzmann", "sbc-linear6", "sbc-linear5-slip",
                "sbc-grid16-one-trajectory"]
PEERS = [f"{name}-peers.yaml" for name in SBC_PROBLEMS]

# The rule's choices (docs/tuning.md) and the family configs that must use them.
CHOSEN = {  # method (or method@family) -> (values, family configs)
    # Gridworld features (gridworld-features-dev-all.yaml, l = 16 and 32 pooled): BIRL
    "birl": ({"alpha": 100.0, "step_size": 0.1},
             ["scale-features.yaml", "scale-features-64.yaml", "scale-features-128.yaml"]),
    # Gridworld linear (gridworld-linear-dev-all.yaml, l = 4 and 6 pooled): AVRIL's updates
    "avril": ({"steps": 2000},
              ["sbc-fig1-optimal.yaml", "sbc-linear6.yaml", "sbc-linear5-slip.yaml", "sweep-size.yaml",
               "scale-features.yaml", "scale-features-64.yaml", "scale-features-128.yaml", *PEERS]),
    # Gridworld linear: BIRL unchanged (every setting tied at nEVD 0; the SBC configs' chains)
    "birl@linear": ({"alpha": 1.0, "step_size": 0.05, "num_samples": 18000, "warmup_steps": 2000},
                    ["sbc-fig1-optimal.yaml", "sbc-linear6.yaml", "sbc-linear5-slip.yaml", *PEERS]),
    # ICU-Sepsis synthetic (sepsis-dev-baselines.yaml): BIRL's alpha, AVRIL's regulariser
    "birl@sepsis": ({"alpha": 10.0, "step_size": 0.1}, ["sepsis-synthetic.yaml"]),
    "avril@sepsis": ({"lam": 0.1, "steps": 2000}, ["sepsis-synthetic.yaml"]),
    # ICU-Sepsis synthetic (sepsis-dev-peers.yaml): MaxEnt's alpha, NPE's budget (the default: K simulations)
    "maxent@sepsis": ({"alpha": 10.0, "max_iter": 500, "lr": 0.05}, ["sepsis-synthetic.yaml"]),
    "npe@sepsis": ({"simulations": None, "hidden_features": 50}, ["sepsis-synthetic.yaml"]),
    # Gridworld linear: MaxEnt's iterations, NPE's budget and width, NLE's width (Figure 1 configs)
    "maxent": ({"max_iter": 200}, ["default/fig1-beta-pos.yaml", "default/fig1-beta-neg.yaml", *PEERS]),
    "npe": ({"simulations": 1000, "hidden_features": 100},
            ["default/fig1-beta-pos.yaml", "default/fig1-beta-neg.yaml", *PEERS]),
    "nle": ({"hidden_features": 100}, ["default/fig1-beta-pos.yaml", "default/fig1-beta-neg.yaml", *PEERS]),
    # MountainCar (mountaincar-dev-all.yaml): KD-BIRL's h', BIRL's chain, AVRIL unchanged, MaxEnt's iterations
    "kdbirl@mountaincar": ({"state_bandwidth": 0.002, "reward_bandwidth": 0.3}, ["mountaincar.yaml"]),
    "birl@mountaincar": ({"alpha": 1.0, "step_size": 0.1, "num_samples": 800, "warmup_steps": 200},
                         ["mountaincar.yaml"]),
    "avril@mountaincar": ({"lam": 1.0, "steps": 2000}, ["mountaincar.yaml"]),
    "maxent@mountaincar": ({"lr": 0.05, "max_iter": 200}, ["mountaincar.yaml"]),
}


def test_there_are_dev_configs_for_both_gridworld_families():
    names = {p.name for p in DEV}
    assert {"gridworld-features-dev-all.yaml", "gridworld-linear-dev-all.yaml",
            "gridworld-features-dev-birl.yaml", "mountaincar-dev-all.yaml"} <= names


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


def test_sepsis_peers_dev_config_shares_the_family_problem_and_lists_every_peer():
    dev = load_config(CONFIGS / "sepsis-dev-peers.yaml")
    family = load_config(CONFIGS / "sepsis-synthetic.yaml")
    assert dev.seeds == load_config(CONFIGS / "sepsis-dev-baselines.yaml").seeds == [1300, 1301, 1302]
    assert dev.env == family.env and dev.reward == family.reward and dev.demos == family.demos
    names = {k.split("@", 1)[0] for k in dev.method_settings()}
    assert names == {"maxent", "npe", "nle"}
    assert "nle" not in family.method_settings()  # over the budget (docs/tuning.md)


def test_dev_seed_check_would_catch_a_clash():
    # the check above compares the integers the harness seeds truths with: seed 0 is every config's
    reported = {s for p in REPORTED for s in load_config(p).seeds}
    assert 0 in reported and 1100 not in reported and 1200 not in reported
    assert not reported & set(range(1400, 1403))  # MountainCar's dev truths


def test_mountaincar_dev_config_draws_its_truths_from_the_prior_on_the_reported_problem():
    dev, rep = load_config(CONFIGS / "mountaincar-dev-all.yaml"), load_config(CONFIGS / "mountaincar.yaml")
    assert dev.seeds == [1400, 1401, 1402] and dev.reward.true == "sample"
    assert dev.env == rep.env and dev.reward.family == rep.reward.family  # the same task and reward family
    # every method the reported config runs has candidates, its current setting among them (untagged)
    names = {k.split("@", 1)[0] for k in dev.method_settings()}
    assert names == set(rep.method_settings()) == {"kdbirl", "birl", "avril", "maxent"}
    for name in rep.method_settings():
        assert sum(k.split("@", 1)[0] == name for k in dev.method_settings()) >= 3


@pytest.mark.parametrize("method", sorted(CHOSEN))
def test_family_configs_use_the_chosen_values(method):
    values, files = CHOSEN[method]
    for name in files:
        cfg = load_config(CONFIGS / name)
        s = cfg.method_settings()[method.split("@", 1)[0]]  # NAME@FAMILY: the config's NAME entry
        got = {k: getattr(s, k) for k in values}
        assert got == values, f"{name}: methods.{method} has {got}, docs/tuning.md chose {values}"


PEER_METHODS = {"kdbirl", "birl", "avril", "maxent", "npe", "nle"}


@pytest.mark.parametrize("name", SBC_PROBLEMS)
def test_sbc_peers_config_is_its_problem_with_every_method(name):
    # same problem and first seed: `kdbirl sbc` draws the same truths and expert data (its seeds come
    # from the config's first seed and the simulation index), so the tables compare methods on one set
    base, peers = load_config(CONFIGS / f"{name}.yaml"), load_config(CONFIGS / f"{name}-peers.yaml")
    assert peers.seeds[0] == base.seeds[0]
    for part in ("env", "reward", "demos"):
        assert getattr(peers, part) == getattr(base, part), f"{name}-peers.yaml: {part} differs from {name}.yaml"
    got, want = peers.method_settings(), base.method_settings()
    assert {k.split("@", 1)[0] for k in got} == PEER_METHODS
    # KD-BIRL's keys are the acceptance config's, with the same settings (its default on the grid, the paper's)
    assert {"kdbirl@grid", "kdbirl@paper"} <= set(got)
    for key in ("kdbirl@grid", "kdbirl@paper"):
        if key in want:
            assert got[key] == want[key], f"{name}-peers.yaml: methods.{key} differs from {name}.yaml"


def test_a_bad_dev_value_fails_in_one_line(tmp_path):
    cfg = load_config(CONFIGS / "gridworld-features-dev-all.yaml").model_dump(mode="json", exclude_none=True)
    cfg["methods"]["birl@a10-s0.1"]["step_size"] = -0.1
    with pytest.raises(ConfigError) as err:
        parse_config(cfg)
    msg = str(err.value)
    assert "methods.birl@a10-s0.1" in msg and "step_size" in msg and "\n" not in msg


# --- the rule itself (scripts/tune.py's summarise) ---------------------------------------------


def _tune():
    spec = importlib.util.spec_from_file_location("tune", CONFIGS.parent / "scripts" / "tune.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


TUNE = _tune()


def _cells(table: dict[str, tuple[list[float], float]], alphas: dict[str, float] | None = None) -> dict:
    cells = {}
    for key, (nevd, cpu) in table.items():
        for i, x in enumerate(nevd):
            cells[f"16|{key}|{i}"] = {"value": 16, "key": key, "seed": 1100 + i, "nevd": x, "seconds": 3 * cpu,
                                       "cpu_seconds": cpu, "accept_prob": None,
                                       "settings": {"alpha": (alphas or {}).get(key, 1.0)}}
    return {"cells": cells}


def test_rule_takes_the_cheapest_within_one_standard_error_and_respects_the_budget():
    data = _cells({
        "m": ([0.30, 0.32, 0.31], 5.0),            # current, worse
        "m@best": ([0.10, 0.14, 0.12], 50.0),       # lowest mean within budget, s.e. 0.012
        "m@tied": ([0.12, 0.13, 0.125], 10.0),      # within one s.e. of the best, cheaper: chosen
        "m@fast-bad": ([0.20, 0.21, 0.22], 1.0),    # cheapest, not tied
        "m@over": ([0.0, 0.0, 0.0], 100.0),         # best of all, over the 60 s budget
        "m@partial": ([0.0], 1.0),                  # not run on every truth
    })
    rows, chosen = TUNE.summarise(data, budget_s=60.0)
    assert chosen[(16, "m")] == {"best": "m@best", "chosen": "m@tied"}
    _, unbudgeted = TUNE.summarise(data, budget_s=None)
    assert unbudgeted[(16, "m")]["chosen"] == "m@over"


def test_rule_equal_cost_ties_go_to_the_smaller_alpha_then_the_current_setting():
    data = _cells({"b": ([0.0, 0.0], 1.0), "b@a10": ([0.0, 0.0], 0.9), "b@a100": ([0.0, 0.0], 0.85)},
                  alphas={"b": 1.0, "b@a10": 10.0, "b@a100": 100.0})
    assert TUNE.summarise(data, None)[1][(16, "b")]["chosen"] == "b"
    data = _cells({"k": ([0.0, 0.0], 1.0), "k@x": ([0.0, 0.0], 0.9)})
    assert TUNE.summarise(data, None)[1][(16, "k")]["chosen"] == "k"
    data = _cells({"k": ([0.0, 0.0], 1.0), "k@x": ([0.0, 0.0], 0.5)})  # measurably cheaper
    assert TUNE.summarise(data, None)[1][(16, "k")]["chosen"] == "k@x"


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.sampled_from(["m", "m@a", "m@b", "m@c", "m@d"]),
                       st.tuples(st.lists(st.floats(0, 2), min_size=3, max_size=3), st.floats(0.01, 120)),
                       min_size=1),
       st.one_of(st.none(), st.floats(1, 100)))
def test_rule_properties(table, budget):
    rows, chosen = TUNE.summarise(_cells(table), budget)
    ok = {k: v for k, v in table.items() if budget is None or v[1] <= budget}
    if not ok:
        assert (16, "m") not in chosen
        return
    row = {r["key"]: r for r in rows if r["value"] == 16}
    pick, best = chosen[(16, "m")]["chosen"], chosen[(16, "m")]["best"]
    assert pick in ok and best in ok
    assert row[best]["mean_nevd"] == min(row[k]["mean_nevd"] for k in ok)
    assert row[pick]["mean_nevd"] <= row[best]["mean_nevd"] + row[best]["se"] + 1e-12
    # nothing tied with the best is cheaper than the pick by more than the cost tie
    tied = [k for k in ok if row[k]["mean_nevd"] <= row[best]["mean_nevd"] + row[best]["se"]]
    assert row[pick]["mean_cpu_s"] <= min(row[k]["mean_cpu_s"] for k in tied) * (1 + TUNE.COST_TIE) + 1e-12


def test_a_stopped_candidate_is_shown_but_never_chosen():
    data = _cells({"n": ([0.3, 0.3, 0.3], 10.0), "n@big": ([0.0], 65.2)})
    data["cells"]["16|n@big|0"].update(nevd=None, stopped=True)
    rows, chosen = TUNE.summarise(data, budget_s=None)  # even with no budget: stopped means over it
    assert chosen[(16, "n")]["chosen"] == "n"
    table = TUNE.markdown(rows, chosen)
    assert "| 16 | `n@big` | stopped at 65 CPU s (truth 1100) | - | - | 65.2 |" in table
    data = _cells({"n@big": ([0.0], 65.2)})
    data["cells"]["16|n@big|0"].update(nevd=None, stopped=True)
    assert TUNE.summarise(data, budget_s=None)[1] == {}


def test_fit_within_stops_a_fit_past_its_cpu_seconds_and_restores_the_handler():
    import signal
    import time

    class Spin:
        def fit(self, problem, *, seed, show_progress):
            t0 = time.process_time()
            while time.process_time() - t0 < 30.0:  # busy: CPU time passes
                sum(range(1000))
            return "finished"

    class Quick:
        def fit(self, problem, *, seed, show_progress):
            return seed

    before = signal.getsignal(signal.SIGPROF)
    c0 = time.process_time()
    with pytest.raises(TUNE._Stopped):
        TUNE._fit_within(Spin(), None, 0, 0.3)
    assert time.process_time() - c0 < 5.0
    assert signal.getsignal(signal.SIGPROF) == before and signal.getitimer(signal.ITIMER_PROF) == (0.0, 0.0)
    assert TUNE._fit_within(Quick(), None, 7, 0.3) == 7 and TUNE._fit_within(Quick(), None, 8, None) == 8
