"""The reliability list of issue 25, one test (or a few) per item: bad demonstration files
(duplicate columns, 23-digit ids, binary and non-UTF-8 files), NaN in a Posterior, boolean
seeds, strict-JSON results, per-run digests checked on resume, sweep-variant errors, ChEES's
stuck-chain warning, and an ``--out`` nothing can be written into."""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from kdbirl import harness, io
from kdbirl.config import ConfigError, parse_config
from kdbirl.demos_io import load_demonstrations
from kdbirl.posterior import Posterior

BASE = {"name": "t", "reward": {"family": "linear", "true": [-1.0, 1.0]}, "methods": {"kdbirl": {}}}
TINY = {
    "name": "tiny",
    "seeds": [0, 1],
    "env": {"size": 3, "gamma": 0.9, "horizon": 6},
    "reward": {"family": "linear", "true": [-1.0, 1.0]},
    "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
    "methods": {"kdbirl@grid": {"inference": "grid", "grid_resolution": 11}},
    "show_progress": False,
}


# -- demonstration files ---------------------------------------------------------------


def test_a_duplicated_csv_column_is_rejected(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text("state,action,state\n0,1,2\n1,0,3\n")
    with pytest.raises(ValueError, match=r"^header: got column 'state' twice in .*d\.csv, expected each column once$"):
        load_demonstrations(path)


def test_a_23_digit_state_id_quotes_the_files_text_without_a_numpy_warning(tmp_path):
    digits = "12345678901234567890123"
    path = tmp_path / "d.csv"
    path.write_text(f"state,action\n0,1\n{digits},0\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's RuntimeWarning of an overflowing cast would raise here
        with pytest.raises(ValueError) as info:
            load_demonstrations(path)
    msg = str(info.value)
    assert msg.startswith(f"states: got '{digits}' at row 1 of ") and "below 2**63" in msg
    assert "-9223372036854775808" not in msg


def test_the_largest_int64_id_reads_exactly_and_one_more_is_rejected(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text(f"state,action\n{2**63 - 1},0\n")
    assert int(load_demonstrations(path).states[0]) == 2**63 - 1  # exact: a float64 column would round it
    path.write_text(f"state,action\n{2**63},0\n")
    with pytest.raises(ValueError, match=f"states: got '{2**63}' at row 0"):
        load_demonstrations(path)


def test_uint64_and_huge_float_ids_in_npz_do_not_wrap(tmp_path):
    path = tmp_path / "d.npz"
    np.savez(path, actions=np.array([0, 1]), states=np.array([1, 2**64 - 1], dtype=np.uint64))
    with pytest.raises(ValueError, match=r"states: got 18446744073709551615 at row 1 .*below 2\*\*63"):
        load_demonstrations(path)
    np.savez(path, actions=np.array([0, 1]), states=np.array([1.0, 1e30]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"states: got 1e\+30 at row 1 .*below 2\*\*63"):
            load_demonstrations(path)


def test_binary_and_non_utf8_csv_files_are_named_as_such(tmp_path):
    path = tmp_path / "d.csv"
    path.write_bytes(b"state,action\n0,1\n\x00\x01\x02\xff")
    with pytest.raises(ValueError, match=r"demos.file: got .*d\.csv', a binary file \(a NUL byte at byte 17\)"):
        load_demonstrations(path)
    path.write_bytes("state,action\n0,1\n".encode("utf-16"))  # a BOM, then NUL-laden UTF-16
    with pytest.raises(ValueError, match="a binary file"):
        load_demonstrations(path)
    path.write_bytes(b"state,action\n0,1\n\xe9t\xe9,0\n")  # Latin-1 text
    with pytest.raises(ValueError, match=r"not UTF-8 text \(invalid continuation byte at byte 17\)"):
        load_demonstrations(path)


def test_a_utf8_byte_order_mark_is_read(tmp_path):
    path = tmp_path / "d.csv"
    path.write_bytes("state,action\n0,1\n2,0\n".encode("utf-8-sig"))
    assert load_demonstrations(path).states.tolist() == [0, 2]


@pytest.mark.parametrize("content, message", [
    (b"state,action,state\n0,1,2\n", "header: got column 'state' twice"),
    (b"state,action\n12345678901234567890123,0\n", "states: got '12345678901234567890123' at row 0"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "a binary file (a NUL byte at byte 8)"),
])
def test_a_bad_demonstrations_file_is_one_line_exit_2_through_the_cli(tmp_path, capsys, content, message):
    from kdbirl.cli import main

    (tmp_path / "d.csv").write_bytes(content)
    config = tmp_path / "c.yaml"
    config.write_text(json.dumps({**TINY, "reward": {"family": "linear"}, "demos": {"file": "d.csv"}}))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert main(["run", str(config), "--out", str(tmp_path / "out")]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert captured.out == "" and not (tmp_path / "out").exists()


# -- Posterior ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_posterior_rejects_non_finite_samples_and_weights(bad):
    R = torch.zeros(4, 3, dtype=torch.float64)
    R[2, 1] = bad
    with pytest.raises(ValueError, match=r"^reward_samples: got (nan|inf|-inf) at index \[2, 1\], expected finite"):
        Posterior("m", reward_samples=R)
    w = torch.full((4,), 0.25, dtype=torch.float64)
    w[3] = bad
    with pytest.raises(ValueError, match=r"^weights: got (nan|inf|-inf) at index \[3\]"):
        Posterior("m", reward_samples=torch.zeros(4, 3), weights=w)
    theta = torch.zeros(4, 2)
    theta[0, 0] = bad
    with pytest.raises(ValueError, match=r"^param_samples: got"):
        Posterior("m", param_samples=theta, reward_basis=torch.ones(3, 2))
    with pytest.raises(ValueError, match=r"^reward_basis: got"):
        Posterior("m", param_samples=torch.zeros(4, 2), reward_basis=torch.tensor([[1.0, bad]] * 3))


def test_posterior_rejects_non_numeric_samples_with_one_value_error():
    with pytest.raises(ValueError, match=r"^reward_samples: got a list, expected real numbers"):
        Posterior("m", reward_samples=[["a", "b"]])
    with pytest.raises(ValueError, match=r"^method: got None"):
        Posterior(None, reward_samples=torch.zeros(2, 2))


def test_posterior_num_chains_that_do_not_divide_say_what_was_expected():
    with pytest.raises(ValueError, match=r"^num_chains: got 2, expected a divisor of the 1 samples"):
        Posterior("m", reward_samples=torch.zeros(1, 1), num_chains=2)


# -- found by the property tests' campaign ------------------------------------------------


@pytest.mark.parametrize("name", ["state_bandwidth", "reward_bandwidth"])
def test_a_subnormal_bandwidth_is_rejected_not_a_nan_likelihood(name):
    from kdbirl.likelihood import CKDELikelihood

    g = torch.Generator().manual_seed(0)
    x, r = torch.rand(6, 2, dtype=torch.float64, generator=g), torch.rand(6, 2, dtype=torch.float64, generator=g)
    with pytest.raises(ValueError, match=rf"^{name}: got 2\.2e-311, expected a positive number >= 2\.2250738585072014e-308"):
        CKDELikelihood(x, r, **{name: 2.2e-311})
    lik = CKDELikelihood(x, r)
    lik.set_expert(x[:3])
    with pytest.raises(ValueError, match=rf"^{name}: got 2\.2e-311"):
        setattr(lik, name, 2.2e-311)
    setattr(lik, name, 2.3e-308)  # the smallest normal floats still give numbers
    assert not torch.isnan(lik(None, r[0]))


# -- config ------------------------------------------------------------------------------


@pytest.mark.parametrize("seeds", [[True], [0, False], [1.0]])
def test_seeds_must_be_integers_not_booleans(seeds):
    with pytest.raises(ConfigError, match=r"^seeds\.\d: got (True|False|1\.0), expected"):
        parse_config({**BASE, "seeds": seeds})


def test_sweep_values_reject_booleans():
    with pytest.raises(ConfigError, match=r"^sweep\.values\.0: got True"):
        parse_config({**BASE, "sweep": {"key": "env.size", "values": [True, 3]}})


def test_a_sweep_variants_error_names_the_variant():
    cfg = {**BASE, "reward": {"family": "nonparametric", "target": [3, 0]},
           "sweep": {"key": "env.size", "values": [5, 3]}}
    with pytest.raises(ConfigError) as info:
        parse_config(cfg)
    assert str(info.value) == ("reward.target: got [3, 0], expected cells in [0, 3) "
                               "(in sweep variant env.size=3)")


def test_a_sweep_variants_input_error_names_the_variant(monkeypatch):
    cfg = parse_config({**TINY, "sweep": {"key": "demos.expert_pairs", "values": [20, 7]}})
    real = harness.run_inputs

    def inputs(c, seed):  # a bad input only this variant has (as a demonstrations row or a reward would be)
        if c.demos.expert_pairs == 7:
            raise ValueError("reward.true: got 3 values, expected 2")
        return real(c, seed)

    monkeypatch.setattr(harness, "run_inputs", inputs)
    with pytest.raises(ValueError) as info:
        harness.check_inputs(cfg)
    assert str(info.value) == "reward.true: got 3 values, expected 2 (in sweep variant demos.expert_pairs=7)"


# -- results files: strict JSON, per-run digests ------------------------------------------


def test_result_json_is_strict_and_reads_back_non_finite_numbers():
    data = {"config": {"name": "NaN"}, "runs": [{"evd": math.nan, "gap": [math.inf, -math.inf, 1.5]}]}
    text = io.dumps_json(data)
    json.loads(text, parse_constant=lambda token: pytest.fail(f"non-strict token {token}"))
    assert '"NaN"' in text and '"Infinity"' in text and '"-Infinity"' in text
    back = io.loads_json(text)
    assert math.isnan(back["runs"][0]["evd"]) and back["runs"][0]["gap"] == [math.inf, -math.inf, 1.5]
    assert back["config"]["name"] == "NaN"  # a config's text stays text
    assert math.isnan(io.loads_json('{"old": NaN}')["old"])  # files of earlier releases still read


def _strict(path: Path) -> dict:
    def refuse(token):
        raise AssertionError(f"{path.name} holds the non-JSON token {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    harness.run_experiment(parse_config(TINY), out)
    return out


def test_results_and_run_records_are_strict_json_with_a_run_digest(tiny_run):
    results = _strict(tiny_run / "results.json")
    cfg = parse_config(TINY)
    for run in results["runs"]:
        assert run["run_sha256"] == harness.run_digest(cfg, run["seed"])
        assert len(run["run_sha256"]) == 64
    for path in (tiny_run / "runs").glob("*.json"):
        assert _strict(path)["run"]["run_sha256"] == harness.run_digest(cfg, int(path.stem.split("-")[-1]))


def test_run_digest_depends_on_config_and_seed_not_on_progress_bars():
    cfg = parse_config(TINY)
    d = harness.run_digest(cfg, 0)
    assert harness.run_digest(cfg.model_copy(update={"show_progress": True}), 0) == d
    assert harness.run_digest(cfg, 1) != d
    assert harness.run_digest(parse_config({**TINY, "demos": {**TINY["demos"], "expert_pairs": 21}}), 0) != d


def _changed_default(monkeypatch):
    """KD-BIRL's settings with another default for a key TINY does not set (as after an upgrade)."""
    from typing import Literal

    from kdbirl.pipeline import KDBIRLMethod, KDBIRLSettings

    class Upgraded(KDBIRLSettings):
        calibration_truths: Literal["prior", "training"] = "prior"

    assert KDBIRLSettings().calibration_truths is None  # the likelihood's own (training for the joint)
    monkeypatch.setattr(KDBIRLMethod, "Settings", Upgraded)


def test_run_digest_sees_a_changed_default_that_the_config_does_not_name(monkeypatch):
    cfg = parse_config(TINY)
    before = harness.run_digest(cfg, 0)
    assert harness.resolved_settings(cfg)["kdbirl@grid"]["calibration_truths"] is None
    _changed_default(monkeypatch)
    assert harness.resolved_settings(cfg)["kdbirl@grid"]["calibration_truths"] == "prior"
    assert harness.run_digest(cfg, 0) != before
    assert harness.config_hash(cfg) == "f17e3b6aaadc58bb"  # results.json's own hash is the config's alone


def test_runs_saved_before_a_default_changed_are_run_again(tiny_run, tmp_path, monkeypatch):
    out = tmp_path / "upgraded"
    (out / "runs").mkdir(parents=True)
    for seed in (0, 1):
        (out / "runs" / f"seed-{seed}.json").write_text((tiny_run / "runs" / f"seed-{seed}.json").read_text())
    _changed_default(monkeypatch)
    ran = []
    real = harness.run_one
    monkeypatch.setattr(harness, "run_one", lambda cfg, seed, **kw: ran.append(seed) or real(cfg, seed, **kw))
    results = harness.load_results(harness.run_experiment(parse_config(TINY), out))
    assert ran == [0, 1]
    assert [r["run_sha256"] for r in results["runs"]] == [harness.run_digest(parse_config(TINY), s) for s in (0, 1)]


def test_sbc_records_see_a_changed_default(monkeypatch):
    from kdbirl.studies.sbc import record_digest

    cfg = parse_config(TINY)
    before = record_digest(cfg, "kdbirl@grid")
    assert len(before) == 16
    _changed_default(monkeypatch)
    assert record_digest(cfg, "kdbirl@grid") != before


def test_config_hash_is_unchanged_by_the_run_digests():
    # the hash of a config saved before the digests: results saved then are still reused
    assert harness.config_hash(parse_config(TINY)) == "f17e3b6aaadc58bb"


def test_a_run_record_of_another_run_is_run_again_on_resume(tiny_run, tmp_path, monkeypatch):
    out = tmp_path / "resume"
    (out / "runs").mkdir(parents=True)
    seed0 = io.read_json_object(tiny_run / "runs" / "seed-0.json")
    (out / "runs" / "seed-0.json").write_text(io.dumps_json(seed0))
    (out / "runs" / "seed-1.json").write_text(io.dumps_json(seed0))  # seed 0's record under seed 1's name
    ran = []
    real = harness.run_one
    monkeypatch.setattr(harness, "run_one", lambda cfg, seed, **kw: ran.append(seed) or real(cfg, seed, **kw))
    harness.run_experiment(parse_config(TINY), out)
    assert ran == [1]  # seed 0's record matches its digest and is reused; the copy is redone
    assert harness.comparable_results(harness.load_results(out)) == \
        harness.comparable_results(harness.load_results(tiny_run))


def test_a_run_record_without_a_digest_is_reused_and_given_one(tiny_run, tmp_path, monkeypatch):
    out = tmp_path / "legacy"
    (out / "runs").mkdir(parents=True)
    for seed in (0, 1):
        saved = io.read_json_object(tiny_run / "runs" / f"seed-{seed}.json")
        del saved["run"]["run_sha256"]  # as a release before the digests wrote it
        (out / "runs" / f"seed-{seed}.json").write_text(json.dumps(saved))
    monkeypatch.setattr(harness, "run_one", lambda *a, **k: pytest.fail("a saved run was redone"))
    results = harness.load_results(harness.run_experiment(parse_config(TINY), out))
    assert [r["run_sha256"] for r in results["runs"]] == [harness.run_digest(parse_config(TINY), s) for s in (0, 1)]


def test_sbc_json_is_strict(tmp_path):
    from kdbirl.studies.sbc import run_sbc

    path = run_sbc(parse_config(TINY), tmp_path, 2, num_draws=9, show_progress=False)
    _strict(path)
    for record in (tmp_path / "sims").rglob("*.json"):
        _strict(record)


# -- ChEES -------------------------------------------------------------------------------


def _prior():
    from torch.distributions import Independent, Normal

    return Independent(Normal(torch.zeros(1, dtype=torch.float64), 10 * torch.ones(1, dtype=torch.float64)), 1)


def test_chees_warns_about_a_stuck_chain_naming_it():
    from kdbirl.samplers.chees import StuckChainWarning, sample_chees

    start = torch.tensor([[0.05], [0.04], [-0.05], [3.0], [-0.04], [0.03], [-0.03], [0.02]], dtype=torch.float64)
    with pytest.warns(StuckChainWarning, match=r"chains stuck: .*chain 3 \(acceptance 0\)") as record:
        result = sample_chees(lambda th: -1e4 * th.pow(4).sum(-1), _prior(), num_chains=8, num_samples=50,
                              warmup_steps=50, initial_positions=start, num_superchains=2, show_progress=False)
    assert 3 in result.diagnostics["stuck_chains"]
    assert torch.all(result.samples[3] == 3.0)  # it never moved from its start
    assert not any("collapsed" in str(w.message) for w in record)


def test_chees_warns_when_the_step_size_collapses():
    from kdbirl.samplers.chees import StuckChainWarning, sample_chees

    def rough(th):  # a saw-tooth of height 200 every 1e-3: no step but a vanishing one is ever accepted
        return -0.5 * th.pow(2).sum(-1) + 200 * torch.frac(1000 * th).sum(-1)

    with pytest.warns(StuckChainWarning, match=r"step size collapsed to .* every chain \(0 \.\. 7\)"):
        result = sample_chees(rough, _prior(), num_chains=8, num_samples=20, warmup_steps=100, num_superchains=2,
                              max_leapfrog_steps=8, show_progress=False)
    assert result.diagnostics["step_size_collapsed"] is True


def test_chees_on_a_gaussian_gives_no_stuck_warning():
    from kdbirl.samplers.chees import sample_chees

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = sample_chees(lambda th: -0.5 * th.pow(2).sum(-1), _prior(), num_chains=8, num_samples=60,
                              warmup_steps=60, num_superchains=2, show_progress=False)
    assert result.diagnostics["stuck_chains"] == [] and result.diagnostics["step_size_collapsed"] is False


# -- an --out that cannot be written ------------------------------------------------------


@pytest.mark.parametrize("where", ["proc", "under_a_file"])
def test_an_unwritable_out_is_one_line_exit_2_and_writes_nothing(tmp_path, monkeypatch, capsys, where):
    """Tests run as root, whom permission bits do not stop: the unwritable places are /proc (a
    pseudo-filesystem in which nobody creates anything) and a path below a regular file."""
    from kdbirl.cli import main

    if where == "proc":
        if not Path("/proc").is_dir():
            pytest.skip("no /proc")
        out = "/proc/kdbirl-test/out"
    else:
        (tmp_path / "a-file").write_text("x")
        out = str(tmp_path / "a-file" / "out")
    config = tmp_path / "tiny.yaml"
    config.write_text(json.dumps(TINY))  # JSON is YAML
    monkeypatch.chdir(tmp_path)
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    assert main(["run", str(config), "--out", out]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"kdbirl: error: --out: got '{out}', expected a"), lines
    assert captured.out == ""
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing written here (nor a probe left)
    assert not Path("/proc/kdbirl-test").exists()


def test_the_truths_returns_are_timed_once_per_run_and_leave_each_methods_metrics_as_alone():
    from kdbirl import metrics
    from kdbirl.envs import gridworld_model

    cfg = parse_config({**TINY, "env": {**TINY["env"], "slip": 0.1}, "seeds": [0]})
    entry = harness.run_one(cfg, 0, show_progress=False)
    assert entry["truth_metrics_s"] >= 0.0
    truth = torch.tensor(entry["true_reward"], dtype=torch.float64)
    fresh = gridworld_model(3, gamma=0.9, slip=0.1)  # a model with nothing cached
    mean = torch.tensor(entry["methods"]["kdbirl@grid"]["posterior_mean_reward"], dtype=torch.float64)
    assert entry["methods"]["kdbirl@grid"]["metrics"]["nevd"] == pytest.approx(
        float(metrics.normalized_evd(fresh, truth, mean)), abs=1e-10)
