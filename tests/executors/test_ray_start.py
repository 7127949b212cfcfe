"""The lean local Ray instance (kdbirl.executors.ray.start_local_instance): its workers have
imported kdbirl's task modules before their first task and run at the caller's niceness, the
autoscaler and log monitors are stopped, and the caller's environment is left as it was.
The bridge that runs tasks while the instance starts: same results, and a task that kills
it runs again on Ray."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

pytest.importorskip("ray")

from kdbirl.executors.process import ProcessExecutor, can_fork  # noqa: E402
from kdbirl.executors.ray import BRIDGE_NICENESS, LOCAL_ENVIRONMENT, WORKER_PRELOAD, _environment  # noqa: E402

CHILD = """
import json, os, sys
import ray
from kdbirl.executors.ray import RayExecutor
from kdbirl.executors import Task
from test_ray_start import worker_state

before = os.environ.get("PYTHONPATH")
with RayExecutor(workers=2, bridge=False) as ex:
    outcomes = ex.run([Task(f"t{i}", worker_state, ()) for i in range(2)], show_progress=False)
    node = ray._private.worker._global_node
    daemons = sorted({kind for kind, _ in node.live_processes()})
print(json.dumps({"workers": [o.value for o in outcomes], "errors": [o.error for o in outcomes],
                  "nice": os.nice(0),
                  "daemons": daemons, "same_env": os.environ.get("PYTHONPATH") == before
                  and "RAY_raylet_client_connect_timeout_milliseconds" not in os.environ}))
"""


BRIDGE_CHILD = """
import json, os, time
from kdbirl.threads import use_single_thread
use_single_thread()  # as the entry points do: the bridge forks only a one-thread process
from kdbirl.executors import Task, raise_failures
from kdbirl.executors.ray import RayExecutor
from test_ray_start import slow_square, square_unless_on_bridge

with RayExecutor(workers=2, bridge=True) as ex:
    assert ex._bridge is not None
    bridge_pid = next(iter(ex._bridge._pool._processes))
    slow = ex.run([Task(f"s{i}", slow_square, (i,)) for i in range(24)], show_progress=False)
    ray_up = ex._bridge is None
    # the instance is up now: no bridge for a later run
    again = ex.run([Task("again", slow_square, (5,))], show_progress=False)
with RayExecutor(workers=2, bridge=True) as ex:
    # the first task goes to the bridge and kills it: it runs again on Ray
    dies = ex.run([Task(f"d{i}", square_unless_on_bridge, (i, os.getpid())) for i in range(3)], show_progress=False)
with RayExecutor(workers=2, bridge=True) as ex:
    # pickle cannot ship a lambda to the bridge, Ray's cloudpickle can: it runs on Ray
    local = ex.run([Task("lambda", lambda: 7)], show_progress=False)
with RayExecutor(workers=2, bridge=True) as ex:
    # a task still running on the bridge when the grace after the start ends is abandoned: Ray runs it
    t0 = time.monotonic()
    hang = ex.run([Task("hang", square_unless_on_bridge, (3, os.getpid(), "hang"))], show_progress=False)
    hang_s = time.monotonic() - t0
print(json.dumps({"slow": [o.value for o in slow], "errors": [o.error for o in slow + again + dies + local + hang], "local": local[0].value,
                  "hang": hang[0].value, "hang_s": hang_s,
                  "bridge_pid": bridge_pid, "ray_up": ray_up, "again": again[0].value, "driver": os.getpid(),
                  "nice": os.nice(0), "dies": [o.value for o in dies]}))
"""


def slow_square(i: int) -> tuple[int, int, int]:
    """``i * i``, where it ran (process id, niceness); takes half a second (12 s for 24 alone: longer than a start)."""
    time.sleep(0.5)
    return i * i, os.getpid(), os.nice(0)


def square_unless_on_bridge(i: int, driver_pid: int, there: str = "die") -> tuple[int, int]:
    """On the driver's bridge (a child of the driver): kill it (``die``) or hang (``hang``)."""
    if os.getppid() == driver_pid:
        if there == "hang":
            time.sleep(600)
        os._exit(3)
    return i * i, os.getpid()


def _child(code: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.path.dirname(__file__), *sys.path])}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_the_bridge_runs_tasks_while_the_instance_starts_and_what_it_cannot_run_reruns_on_ray():
    result = _child(BRIDGE_CHILD)
    assert result["errors"] == [None] * 30 and result["local"] == 7
    assert result["hang"][0] == 9 and result["hang"][1] != result["driver"] and result["hang_s"] < 60
    assert [v[0] for v in result["slow"]] == [i * i for i in range(24)]
    where = [v[1] for v in result["slow"]]
    on_bridge = [v for v in result["slow"] if v[1] == result["bridge_pid"]]
    # the bridge took the first task at once, at its lower priority; Ray's workers took the rest
    assert where[0] == result["bridge_pid"] and 1 <= len(on_bridge) < 24
    assert {v[2] for v in on_bridge} == {result["nice"] + BRIDGE_NICENESS}
    assert result["ray_up"] and result["again"][0] == 25 and result["again"][1] != result["bridge_pid"]
    assert [v[0] for v in result["dies"]] == [0, 1, 4]
    assert all(v[1] != result["driver"] for v in result["dies"])


def test_the_bridge_forks_only_a_process_on_one_torch_thread_without_cuda_or_ray(monkeypatch):
    import ray
    import torch

    def patched(*changes):
        with monkeypatch.context() as m:
            m.setattr(ray, "is_initialized", lambda: False)  # this test session may hold a Ray instance
            for owner, name, value in changes:
                m.setattr(owner, name, value)
            return can_fork()

    assert patched()  # the test session runs one thread, no CUDA
    assert not patched((torch.cuda, "is_initialized", lambda: True))
    assert not patched((torch, "get_num_threads", lambda: 2))
    assert not patched((ray, "is_initialized", lambda: True))
    with monkeypatch.context() as m:
        m.setattr(torch, "get_num_threads", lambda: 2)
        with pytest.raises(ValueError, match=r"start_method: got 'fork', expected a platform with fork, torch on one thread"):
            ProcessExecutor(1, start_method="fork")


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"start_method": "forkserver"}, r"start_method: got 'forkserver', expected one of auto, spawn, fork"),
    ({"niceness": -1}, r"niceness: got -1, expected an integer >= 0"),
])
def test_process_executor_rejects_bad_options(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ProcessExecutor(1, **kwargs)


def worker_state() -> dict[str, bool | int]:
    """In a worker: its niceness, and which of the preloaded modules it has (this task and its
    module import none of them)."""
    return {"nice": os.nice(0), "retry_ms": os.environ.get("RAY_raylet_client_connect_timeout_milliseconds"),
            **{name: name in sys.modules for name in WORKER_PRELOAD}}


def test_a_fresh_local_instance_is_lean():
    # a fresh process, so that the workers are new ones (the session's instance has run other tasks)
    result = _child(CHILD)
    assert result["errors"] == [None, None]
    for got in result["workers"]:
        # nothing these workers ran imports these modules: each worker did, as it started;
        # and they run at the caller's priority (Ray's default would be +15)
        # and they got the local instance's environment (LOCAL_ENVIRONMENT) through the raylet
        assert got == {"nice": result["nice"], "retry_ms": LOCAL_ENVIRONMENT["RAY_raylet_client_connect_timeout_milliseconds"],
                       **{name: True for name in WORKER_PRELOAD}}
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
