"""The harness and the CLI on executors: identical results everywhere, a failing
run reported and redone alone, resumption after an interrupt, bad input."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kdbirl import harness
from kdbirl.cli import main
from kdbirl.config import parse_config
from kdbirl.executors import Executor, Task, TaskFailures

CONFIG = {
    "name": "tiny-sweep",
    "seeds": [0, 1],
    "env": {"size": 3, "gamma": 0.9, "horizon": 6},
    "reward": {"family": "linear", "true": [-1.0, 1.0]},
    "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
    "sweep": {"key": "env.size", "values": [3, 4]},
    "methods": {"kdbirl@grid": {"inference": "grid", "grid_resolution": 11},
                "birl": {"num_samples": 250, "warmup_steps": 50}},
    "show_progress": False,
}
RUN_IDS = ["env.size=3-seed-0", "env.size=3-seed-1", "env.size=4-seed-0", "env.size=4-seed-1"]


def explode(run_id: str) -> None:
    raise RuntimeError(f"deliberate failure in {run_id}")


class Rigged(Executor):
    """Wraps an executor: records the task ids it is given, fails some, or
    raises KeyboardInterrupt (as Ctrl-C would) after ``interrupt_after`` ends."""

    def __init__(self, inner: Executor, *, fail: tuple[str, ...] = (), interrupt_after: int | None = None) -> None:
        super().__init__(inner.workers)
        self.inner, self.fail, self.interrupt_after, self.submitted = inner, fail, interrupt_after, []

    def run(self, tasks, *, on_done=None, **kwargs):
        self.submitted = [t.task_id for t in tasks]
        ended = []

        def hook(outcome):
            on_done(outcome)
            ended.append(outcome)
            if self.interrupt_after is not None and len(ended) >= self.interrupt_after:
                raise KeyboardInterrupt

        tasks = [Task(t.task_id, explode, (t.task_id,)) if t.task_id in self.fail else t for t in tasks]
        return self.inner.run(tasks, on_done=hook, **kwargs)

    def _run(self, tasks, progress, done):  # pragma: no cover - run() is overridden
        raise NotImplementedError


def differences(a, b, path: str = "") -> list[str]:
    """Paths where two JSON values differ (the first few), for a readable failure."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in
                (differences(a[k], b[k], f"{path}.{k}") if k in a and k in b else [f"{path}.{k}: missing"])][:12]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}[{i}]")][:12]
    return [] if a == b else [f"{path}: {str(a)[:60]} != {str(b)[:60]}"]


def assert_same_results(got, reference) -> None:
    assert differences(harness.comparable_results(got), harness.comparable_results(reference)) == []


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return harness.load_results(harness.run_experiment(parse_config(CONFIG), out))


def test_results_are_identical_on_every_executor_but_timings(executor, reference, tmp_path):
    path = harness.run_experiment(parse_config(CONFIG), tmp_path, executor=executor)
    got = harness.load_results(path)
    assert [r["sweep"]["value"] for r in got["runs"]] == [3, 3, 4, 4]
    assert_same_results(got, reference)
    assert got["runs"][0]["methods"]["birl"]["runtime_s"]["total"] > 0  # timings are there, just not compared


def test_a_failing_run_is_reported_the_others_saved_and_a_rerun_redoes_it_alone(ray_executor, reference, tmp_path):
    cfg = parse_config(CONFIG)
    rigged = Rigged(ray_executor, fail=("env.size=4-seed-0",))
    with pytest.raises(TaskFailures) as info:
        harness.run_experiment(cfg, tmp_path, executor=rigged)
    (failure,) = info.value.failures
    assert failure.task_id == "env.size=4-seed-0"
    assert failure.error == "RuntimeError: deliberate failure in env.size=4-seed-0"
    assert sorted(p.stem for p in (tmp_path / "runs").glob("*.json")) == sorted(set(RUN_IDS) - {failure.task_id})
    assert not (tmp_path / "results.json").exists()
    again = Rigged(ray_executor)
    got = harness.load_results(harness.run_experiment(cfg, tmp_path, executor=again))
    assert again.submitted == ["env.size=4-seed-0"]
    assert_same_results(got, reference)


def test_an_interrupt_stops_the_workers_leaves_no_partial_file_and_the_rerun_resumes(process_executor, reference,
                                                                                      tmp_path):
    cfg = parse_config(CONFIG)
    with pytest.raises(KeyboardInterrupt):
        harness.run_experiment(cfg, tmp_path, executor=Rigged(process_executor, interrupt_after=1))
    assert process_executor._pool is None  # its workers were terminated
    files = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(files) == 1 and files[0].removesuffix(".json") in RUN_IDS  # no temporary files
    assert not (tmp_path / "results.json").exists()
    again = Rigged(process_executor)
    got = harness.load_results(harness.run_experiment(cfg, tmp_path, executor=again))
    assert sorted(again.submitted) == sorted(set(RUN_IDS) - {files[0].removesuffix(".json")})
    assert_same_results(got, reference)


@pytest.mark.parametrize("args, message", [
    (["--workers", "0"], "kdbirl: error: workers: got 0, expected an integer >= 1"),
    (["--executor", "ray", "--ray-address", "127.0.0.1:1"], "kdbirl: error: ray_address: got '127.0.0.1:1'"),
    (["--executor", "dask"], "kdbirl: error: executor: got 'dask', expected one of serial, process, ray"),
])
def test_cli_bad_executor_input_exits_2_with_one_line_and_writes_nothing(args, message, tmp_path, capsys):
    pytest.importorskip("ray")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps(CONFIG))
    assert main(["run", str(cfg), "--out", str(tmp_path / "out"), *args]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message)
    assert not (tmp_path / "out").exists()


def test_cli_without_ray_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps(CONFIG))
    assert main(["run", str(cfg), "--out", str(tmp_path / "out"), "--executor", "ray"]) == 2
    assert capsys.readouterr().err.strip() == ("kdbirl: error: executor: got 'ray', expected the optional "
                                               "Ray extra (install kdbirl[ray])")


def test_cli_lists_failed_runs_and_exits_1(tmp_path, capsys, monkeypatch):
    from kdbirl.executors import TaskOutcome

    def failing(cfg, out, **kwargs):
        raise TaskFailures([TaskOutcome("seed-3", error="ValueError: boom")], total=4)

    monkeypatch.setattr(harness, "run_experiment", failing)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps(CONFIG))
    assert main(["run", str(cfg), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "kdbirl: run seed-3 failed: ValueError: boom"
    assert err[1].startswith("kdbirl: 1 of 4 runs failed; the others are saved")


@pytest.mark.slow
def _sigint_ignored() -> bool | None:
    """Whether this process ignores SIGINT at the OS level (``/proc``; ``None`` where unknown)."""
    try:
        mask = next(line for line in Path("/proc/self/status").read_text().splitlines() if line.startswith("SigIgn:"))
    except (OSError, StopIteration):
        return None
    return bool(int(mask.split()[1], 16) & (1 << (signal.SIGINT - 1)))


def test_ctrl_c_on_the_process_executor_exits_130_and_kills_every_worker(tmp_path):
    """A real SIGINT to the whole process group, as a terminal sends it."""
    # 24 runs, so that work is left when the first run file appears even on a loaded machine (with 6,
    # once the metrics got faster, a fresh-clone CI run had finished them all before the signal: exit 0)
    data = dict(CONFIG, seeds=list(range(24)), sweep=None, methods={"birl": {"num_samples": 19900, "warmup_steps": 100}})
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps(data))
    out = tmp_path / "out"
    # a shell starts a foreground job with SIGINT at its default; a disposition this test process
    # may have inherited or been given (SIG_IGN survives exec, and Python then installs no
    # KeyboardInterrupt handler) is not the CLI's to see
    ignored = _sigint_ignored()
    proc = subprocess.Popen([sys.executable, "-m", "kdbirl.cli", "run", str(cfg), "--out", str(out),
                             "--executor", "process", "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not list((out / "runs").glob("*.json")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, f"{err} (SIGINT ignored in the test process: {ignored})"
    assert err.strip().splitlines()[-1].startswith("kdbirl: interrupted; finished runs are saved")
    assert not (out / "results.json").exists()
    assert all(p.suffix == ".json" and not p.name.startswith(".") for p in (out / "runs").iterdir())
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # the group is empty once every worker is gone
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("worker processes outlived the interrupted run")


SBC_CONFIG = {
    "name": "tiny-sbc",
    "seeds": [0],
    "env": {"size": 3, "gamma": 0.9, "horizon": 6},
    "reward": {"family": "linear", "true": [-1.0, 1.0], "prior": {"low": -1.0, "high": 1.0}},
    "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
    "methods": {"kdbirl@paper": {"inference": "grid", "grid_resolution": 11, "calibration": "none"},
                "birl": {"num_samples": 250, "warmup_steps": 50}},
    "show_progress": False,
}


@pytest.fixture(scope="module")
def sbc_reference(tmp_path_factory):
    from kdbirl.studies.sbc import run_sbc

    path = run_sbc(parse_config(SBC_CONFIG), tmp_path_factory.mktemp("sbc-serial"), 3)
    return json.loads(path.read_text())


def test_sbc_json_is_identical_on_every_executor_and_a_failed_simulation_is_redone_alone(executor, sbc_reference,
                                                                                         tmp_path):
    from kdbirl.studies.sbc import run_sbc

    cfg = parse_config(SBC_CONFIG)
    rigged = Rigged(executor, fail=("birl/sim-00001",))
    with pytest.raises(TaskFailures, match=r"1 of 6 tasks failed: birl/sim-00001: RuntimeError: deliberate"):
        run_sbc(cfg, tmp_path, 3, executor=rigged)
    assert not (tmp_path / "sbc.json").exists()
    again = Rigged(executor)
    got = json.loads(run_sbc(cfg, tmp_path, 3, executor=again).read_text())
    assert again.submitted == ["birl/sim-00001"]
    assert got["methods"]["birl"]["seconds_per_sim"] > 0
    assert_same_results(got, sbc_reference)
