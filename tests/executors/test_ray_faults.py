"""Faults on a Ray cluster: a worker node killed in the middle of a sweep. The runs lost with
it are run again by :class:`~kdbirl.executors.ray.RayExecutor` (its own retry, not Ray's: its
tasks have ``max_retries=0``) on the node that joins, and the results equal a serial run's.

The cluster (``ray.cluster_utils.Cluster``) lives in a child process, so that it never meets the
local instance the other executor tests share in this one. Nothing in the sequence is left to
timing:

- the head has no CPU for tasks and the first worker node two, so every run starts there;
- each run goes through a gate (:data:`GATE`): on the first worker node every run but the
  sweep's first writes a marker and then waits for the node to die (a run that was never
  lost fails after ``GATE_WAIT_S``), so the first run ends, and the next two are certainly in
  flight there, blocked, when the node is killed;
- the node is killed from the first result's ``on_done``, once both markers exist, and a second
  worker node (one CPU) joins, where the gate lets every run through.

So exactly the two blocked runs are lost; the executor must see both as node losses
(``node_losses``) and run them again, and the fourth run starts on the new node."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray")

CONFIG = {
    "name": "node-loss",
    "seeds": [0, 1],
    "env": {"size": 3, "gamma": 0.9, "horizon": 6},
    "reward": {"family": "linear", "true": [-1.0, 1.0]},
    "demos": {"expert_pairs": 20, "training_pairs": 200, "training_rewards": 20},
    "sweep": {"key": "env.size", "values": [3, 4]},
    "methods": {"kdbirl@grid": {"inference": "grid", "grid_resolution": 11},
                "birl": {"num_samples": 250, "warmup_steps": 50}},
    "show_progress": False,
}

GATE_WAIT_S = 180
"""Seconds a blocked run waits for its node to die before it fails the test."""

CHILD = """
import json, os, sys, time
from pathlib import Path
import ray
from ray.cluster_utils import Cluster
from kdbirl.threads import use_single_thread
use_single_thread()
from kdbirl import harness
from kdbirl.config import parse_config
from kdbirl.executors import Executor, Task
from kdbirl.executors.ray import RayExecutor

cfg, out, wait_s = parse_config(json.loads(sys.argv[1])), Path(sys.argv[2]), float(sys.argv[3])
serial = harness.comparable_results(harness.load_results(harness.run_experiment(cfg, out / "serial")))
gate = out / "gate"
gate.mkdir()


def gated(gate_dir, doomed_node, free, task_id, fn, args, kwargs):
    # runs on a Ray worker (cloudpickled by value from this script): on the doomed node every run
    # but the free one says so and waits there until the node (and this process with it) dies
    node = ray.get_runtime_context().get_node_id()
    Path(gate_dir, f"{task_id}@{node}").touch()
    if node == doomed_node and not free:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            time.sleep(0.05)
        raise RuntimeError(f"gate: {task_id} waited {wait_s} s on the node to be killed, which never died")
    return fn(*args, **kwargs)


cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
doomed = cluster.add_node(num_cpus=2)
cluster.wait_for_nodes()
ray.init(address=cluster.address, log_to_driver=False)
seen = {}


def markers(node_id):
    return sorted(p.name.split("@")[0] for p in gate.iterdir() if p.name.endswith("@" + node_id))


class KillAfterFirst(Executor):
    # gates every task; as the first run ends, waits until the next two are blocked on the doomed
    # node, kills that node and lets a new one join
    def __init__(self, inner):
        super().__init__(inner.workers)
        self.inner = inner

    def run(self, tasks, *, on_done=None, **kwargs):
        gated_tasks = [Task(t.task_id, gated, (str(gate), doomed.node_id, i == 0, t.task_id, t.fn, t.args,
                                               dict(t.kwargs))) for i, t in enumerate(tasks)]
        first, blocked = tasks[0].task_id, [t.task_id for t in tasks[1:3]]

        def hook(outcome):
            on_done(outcome)
            if seen:
                return
            seen["first_done"] = outcome.task_id
            deadline = time.monotonic() + 60
            while markers(doomed.node_id) != sorted([first, *blocked]) and time.monotonic() < deadline:
                time.sleep(0.05)
            seen["blocked_at_kill"] = [m for m in markers(doomed.node_id) if m != first]
            cluster.remove_node(doomed, allow_graceful=False)
            seen["new_node"] = cluster.add_node(num_cpus=1).node_id
        return self.inner.run(gated_tasks, on_done=hook, **kwargs)

    def _run(self, tasks, progress, done):
        raise NotImplementedError


with RayExecutor(workers=2) as ex:  # joins the cluster this process is connected to
    nodes = len([n for n in ray.nodes() if n["Alive"]])
    retries = ex._remote._default_options.get("max_retries")
    path = harness.run_experiment(cfg, out / "cluster", executor=KillAfterFirst(ex))
    losses = list(ex.node_losses)
ray.shutdown()
cluster.shutdown()
got = harness.comparable_results(harness.load_results(path))
print(json.dumps({"same": got == serial, "losses": losses, "nodes": nodes, "ray_max_retries": retries,
                  "doomed": markers(doomed.node_id), "new": markers(seen.get("new_node", "-")), **seen,
                  "runs": sorted(p.name for p in (out / "cluster" / "runs").iterdir())}))
"""


@pytest.mark.slow
def test_a_sweep_survives_losing_a_worker_node(tmp_path):
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(CONFIG), str(tmp_path), str(GATE_WAIT_S)],
                          capture_output=True, text=True, timeout=420, env=env, cwd=root)
    assert proc.returncode == 0, proc.stderr[-3000:]
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    ids = [f"env.size={v}-seed-{s}" for v in (3, 4) for s in (0, 1)]
    assert found["nodes"] == 2, found  # the head and the first worker node
    assert found["ray_max_retries"] == 0, found  # Ray never reruns our tasks: a rerun is the executor's
    # the sweep's first run ended on the doomed node, the next two were blocked there when it was killed
    assert found["first_done"] == ids[0] and found["blocked_at_kill"] == sorted(ids[1:3]), found
    assert found["doomed"] == sorted(ids[:3]), found
    # exactly those two were lost, each once, and the executor ran them again on the node that joined
    assert sorted(found["losses"]) == sorted(ids[1:3]), found
    assert found["new"] == sorted(ids[1:]), found
    assert found["runs"] == sorted(f"{i}.json" for i in ids)
    assert found["same"], found
