"""One process pool and one local Ray instance (2 CPUs each) for all executor tests:
starting them is the slow part (spawned workers import torch; Ray starts its daemons)."""
from __future__ import annotations

import pytest

from kdbirl.executors import ProcessExecutor, SerialExecutor, make_executor
from kdbirl.threads import use_single_thread

# Session- and module-scoped fixtures run before the function-scoped autouse one in
# tests/conftest.py; results computed here must already be on one thread, as in workers.
use_single_thread()


@pytest.fixture(scope="session")
def process_executor():
    with ProcessExecutor(workers=2) as ex:
        yield ex


@pytest.fixture(scope="session")
def ray_executor():
    pytest.importorskip("ray")
    with make_executor("ray", workers=2) as ex:
        yield ex


@pytest.fixture(params=["serial", "process", "ray"])
def executor(request):
    """Each executor in turn (the pools are shared by the session)."""
    if request.param == "serial":
        return SerialExecutor()
    return request.getfixturevalue(f"{request.param}_executor")
