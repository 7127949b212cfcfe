"""CLI exit codes, atomic results and resuming, and a tiny end-to-end run of every method."""
import json
import subprocess
import sys

import pytest
import yaml

from kdbirl import harness
from kdbirl.cli import main
from kdbirl.config import parse_config

TINY = """
name: tiny
seeds: [0, 1]
env: {size: 3, gamma: 0.9, horizon: 6}
reward: {family: linear, true: [-1.0, 1.0]}
demos: {expert_pairs: 20, training_pairs: 200, training_rewards: 20}
methods:
  kdbirl@grid: {inference: grid, grid_resolution: 21}
  kdbirl: {inference: nuts, num_samples: 60, warmup_steps: 60}
  kdbirl@svi: {inference: svi, svi_steps: 100, num_samples: 100}
  avril: {steps: 100}
  birl: {num_samples: 250, warmup_steps: 50}
show_progress: false
"""


@pytest.fixture
def tiny_config(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


def test_invalid_config_exits_2_with_one_line_and_writes_nothing(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(TINY.replace("gamma: 0.9", "gamma: 1.5"))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "kdbirl.cli", "run", str(bad), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "env.gamma: got 1.5, expected" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_unknown_key_and_missing_results_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(TINY + "colour: blue\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "colour: got 'blue', expected no such key" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert not (tmp_path / "o").exists()


def test_killed_run_leaves_no_results_and_rerun_completes(tiny_config, tmp_path, monkeypatch):
    data = yaml.safe_load(TINY.replace("true:", "'true':"))
    data["methods"] = {"kdbirl@grid": {"inference": "grid", "grid_resolution": 11}}
    cfg = parse_config(data)
    out = tmp_path / "out"
    real = harness.run_one
    calls = []

    def dies_on_second(c, seed, **kw):
        calls.append(seed)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the process is killed half-way
        return real(c, seed, **kw)

    monkeypatch.setattr(harness, "run_one", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        harness.run_experiment(cfg, out, show_progress=False)
    assert not (out / "results.json").exists()
    assert [p.name for p in (out / "runs").iterdir()] == ["seed-0.json"]
    assert not list(out.rglob("*.tmp"))

    calls.clear()
    monkeypatch.setattr(harness, "run_one", lambda c, seed, **kw: (calls.append(seed), real(c, seed, **kw))[1])
    path = harness.run_experiment(cfg, out, show_progress=False)
    assert calls == [1]  # seed 0 was reused
    results = json.loads(path.read_text())
    assert [r["seed"] for r in results["runs"]] == [0, 1]


@pytest.mark.slow
def test_tiny_end_to_end_run_of_every_method(tiny_config, tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(tiny_config), "--out", str(out), "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results) >= {"config", "versions", "env", "runs"}
    assert len(results["env"]["state_coords"]) == 9 and results["env"]["state_coords"][5] == [1, 2]
    assert len(results["runs"]) == 2
    for run in results["runs"]:
        assert len(run["expert_pairs"]) == 20
        assert set(run["methods"]) == {"kdbirl@grid", "kdbirl", "kdbirl@svi", "avril", "birl"}
        for key, rec in run["methods"].items():
            m = rec["metrics"]
            for name in ("evd", "evd_posterior", "nevd", "action_loss", "pearson", "epic", "coverage_90"):
                assert isinstance(m[name], float)
            assert m["evd"] >= 0 and 0 <= m["action_loss"] <= 1 and 0 <= m["coverage_90"] <= 1
            assert 0 <= m["coverage_90_up_to_scale"] <= 1  # the linear family is seen only up to scale
            reused = {"data_reused", "fit_reused"} if key.startswith("kdbirl") else set()  # kdbirl/reuse.py
            assert set(rec["runtime_s"]) == {"data", "fit", "sample", "total", "metrics"} | reused
            assert len(rec["posterior_mean_reward"]) == 9 and len(rec["posterior_std_reward"]) == 9
        assert "grid" in run["methods"]["kdbirl@grid"]
        assert "w1_reference" in run["methods"]["kdbirl"]["metrics"]
    # KD-BIRL recovers the direction of beta on this easy problem
    assert results["runs"][0]["methods"]["kdbirl@grid"]["metrics"]["cosine"] > 0.8
    assert main(["report", str(out)]) == 0
    assert (out / "report.md").is_file()


def test_script_wrappers_exit_2_on_invalid_input(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(TINY.replace("size: 3", "size: 1"))
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, str(root / "scripts/run_experiment.py"), str(bad), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "env.size: got 1" in run.stderr
    rep = subprocess.run([sys.executable, str(root / "scripts/make_report.py"), str(tmp_path / "missing")],
                         capture_output=True, text=True)
    assert rep.returncode == 2 and "does not exist" in rep.stderr
