"""Executors: run many independent tasks serially, on a local process pool or on Ray.

``make_executor("process", workers=2)`` is the one constructor the CLI and
the harness use; :class:`~kdbirl.executors.base.Executor` is the interface
(see ``kdbirl/executors/base.py``). Ray is the optional extra ``kdbirl[ray]``
and is imported only when asked for.
"""
from __future__ import annotations

from typing import Literal

from kdbirl.validate import check_int

from kdbirl.executors.base import (
    Executor, Progress, SerialExecutor, Task, TaskFailures, TaskOutcome, available_cores, call_task,
    raise_failures, worker_setup,
)
from kdbirl.executors.process import ProcessExecutor

ExecutorKind = Literal["serial", "process", "ray"]
EXECUTOR_KINDS: tuple[str, ...] = ("serial", "process", "ray")


def make_executor(kind: str = "serial", workers: int | None = None, ray_address: str | None = None) -> Executor:
    """An executor by name.

    Args:
        kind: ``serial`` | ``process`` | ``ray``.
        workers: worker processes (``process``; default one per core) or
            Ray CPUs / tasks in flight (``ray``); must be >= 1 when given.
        ray_address: ``ray`` only; see :class:`~kdbirl.executors.ray.RayExecutor`.

    Raises:
        ValueError: an unknown kind, ``workers < 1``, an address with a
            non-Ray executor, Ray not installed, or a Ray address that cannot
            be reached (one line each).
    """
    if kind not in EXECUTOR_KINDS:
        raise ValueError(f"executor: got {kind!r}, expected one of {', '.join(EXECUTOR_KINDS)}")
    if workers is not None:
        check_int("workers", workers, minimum=1)  # before Ray starts or a pool spawns
    if kind != "ray" and ray_address is not None:
        raise ValueError(f"ray_address: got {ray_address!r}, expected it only with executor 'ray'")
    if kind == "serial":
        return SerialExecutor()  # `workers` is validated above and has no meaning here
    if kind == "process":
        return ProcessExecutor(workers)
    from kdbirl.executors.ray import RayExecutor

    return RayExecutor(workers, ray_address)


__all__ = [
    "EXECUTOR_KINDS", "Executor", "ExecutorKind", "ProcessExecutor", "Progress", "SerialExecutor", "Task",
    "TaskFailures", "TaskOutcome", "available_cores", "call_task", "make_executor", "raise_failures",
    "worker_setup",
]
