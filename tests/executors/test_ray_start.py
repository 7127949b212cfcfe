"""The lean local Ray instance (kdbirl.executors.ray.start_local_instance): its workers have
imported kdbirl's task modules before their first task and run at the caller's niceness, the
autoscaler and log monitors are stopped, and the caller's environment is left as it was."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytest.importorskip("ray")

from kdbirl.executors.ray import WORKER_PRELOAD, _environment  # noqa: E402

CHILD = """
import json, os, sys
import ray
from kdbirl.executors import Task, make_executor
from test_ray_start import worker_state

before = os.environ.get("PYTHONPATH")
with make_executor("ray", workers=2) as ex:
    outcomes = ex.run([Task(f"t{i}", worker_state, ()) for i in range(2)], show_progress=False)
    node = ray._private.worker._global_node
    daemons = sorted({kind for kind, _ in node.live_processes()})
print(json.dumps({"workers": [o.value for o in outcomes], "errors": [o.error for o in outcomes],
                  "nice": os.nice(0),
                  "daemons": daemons, "same_env": os.environ.get("PYTHONPATH") == before}))
"""


def worker_state() -> dict[str, bool | int]:
    """In a worker: its niceness, and which of the preloaded modules it has (this task and its
    module import none of them)."""
    return {"nice": os.nice(0), **{name: name in sys.modules for name in WORKER_PRELOAD}}


def test_a_fresh_local_instance_is_lean():
    # a fresh process, so that the workers are new ones (the session's instance has run other tasks)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.path.dirname(__file__), *sys.path])}
    proc = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["errors"] == [None, None]
    for got in result["workers"]:
        # nothing these workers ran imports these modules: each worker did, as it started;
        # and they run at the caller's priority (Ray's default would be +15)
        assert got == {"nice": result["nice"], **{name: True for name in WORKER_PRELOAD}}
    assert "raylet" in result["daemons"] and "gcs_server" in result["daemons"]
    assert "monitor" not in result["daemons"] and "log_monitor" not in result["daemons"]
    assert result["same_env"]


def test_the_environment_is_restored_after_the_start(monkeypatch):
    monkeypatch.setenv("KDBIRL_TEST_A", "old")
    monkeypatch.delenv("KDBIRL_TEST_B", raising=False)
    with _environment(KDBIRL_TEST_A="new", KDBIRL_TEST_B="set"):
        assert os.environ["KDBIRL_TEST_A"] == "new" and os.environ["KDBIRL_TEST_B"] == "set"
    assert os.environ["KDBIRL_TEST_A"] == "old" and "KDBIRL_TEST_B" not in os.environ
    with pytest.raises(RuntimeError), _environment(KDBIRL_TEST_A="new"):
        raise RuntimeError("restored on errors too")
    assert os.environ["KDBIRL_TEST_A"] == "old"
