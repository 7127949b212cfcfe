"""A local process pool (standard library ``concurrent.futures``).

Workers ignore SIGINT: Ctrl-C reaches the calling process, which stops the
workers itself, so a worker is never killed half-way through handing back a
result. Each calls :func:`~kdbirl.executors.base.worker_setup` (one torch
thread) once.

How workers start (``start_method``):

- ``fork``: as copies of this process, which has already imported torch and
  kdbirl: nothing to import, so a worker takes its first task at once (a pool
  of two costs 0.03-0.04 s from creation to first results and close, a spawned
  one 1.6-1.8 s, against a 25-s parallel sweep; ``docs/scaling.md``). A fork is
  safe here only because this process runs torch on one thread (a forked child
  cannot use the parent's OpenMP pool), does not use CUDA (a child cannot use
  the parent's context) and holds no Ray connection (the child would share
  Ray's sockets and threads); :func:`can_fork` checks all three.
- ``spawn``: a fresh interpreter per worker, which imports what the task needs;
  a clean state whatever this process did before.
- ``auto`` (the default): ``fork`` where :func:`can_fork` allows it, else
  ``spawn``, decided each time a pool starts (after a worker died, too). A
  pool to be forked is started at the top of :meth:`ProcessExecutor.run`,
  before the progress bar, so that tqdm's monitor thread does not exist yet
  (a fork copies only the calling thread).

A worker that dies (killed, out of memory, a crash in native code) breaks a
``ProcessPoolExecutor`` and every task then in flight fails with it. Those
tasks are run again one at a time in a fresh pool; the one that breaks a
pool while running alone is reported as failed, and the others finish.

The Ray executor's bridge (:mod:`kdbirl.executors.ray`) is a one-worker pool
started with ``fork``: it runs tasks while a local Ray instance starts.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from tqdm.auto import tqdm

from kdbirl.executors.base import Task, TaskOutcome, WindowedExecutor, available_cores, call_task, worker_setup
from kdbirl.validate import check_int


START_METHODS = ("auto", "spawn", "fork")


def can_fork() -> bool:
    """Whether workers may be forked from this process: the platform has ``fork``, torch runs
    on one thread here (the entry points' setting, ``kdbirl/threads.py``), CUDA is not in
    use (a forked child cannot use the parent's CUDA context) and this process holds no Ray
    connection (a child would inherit Ray's sockets and the state of its threads)."""
    import torch

    ray = sys.modules.get("ray")
    ray_up = ray is not None and callable(getattr(ray, "is_initialized", None)) and ray.is_initialized()
    return ("fork" in multiprocessing.get_all_start_methods() and torch.get_num_threads() == 1
            and not torch.cuda.is_initialized() and not ray_up)


def _init_worker(niceness: int = 0) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # tqdm's default lock is a multiprocessing semaphore; one made in a worker that is later
    # terminated is never unlinked, and the resource tracker warns about it at exit
    tqdm.set_lock(threading.RLock())
    if niceness:
        os.nice(niceness)
    worker_setup()


def _ready() -> None:
    """The task :meth:`ProcessExecutor.start` waits on."""


class ProcessExecutor(WindowedExecutor):
    """``workers`` processes on this machine (default: one per core).

    Args:
        workers: worker processes.
        start_method: ``auto`` (default: ``fork`` where :func:`can_fork` allows it,
            else ``spawn``), ``spawn`` (a clean interpreter per worker) or ``fork``
            (a copy of this process; needs :func:`can_fork`).
        niceness: added to each worker's niceness (``0``: this process's priority).
    """

    name = "process"

    def __init__(self, workers: int | None = None, *, start_method: str = "auto", niceness: int = 0) -> None:
        super().__init__(available_cores() if workers is None else workers)
        if start_method not in START_METHODS:
            raise ValueError(f"start_method: got {start_method!r}, expected one of {', '.join(START_METHODS)}")
        if start_method == "fork" and not can_fork():
            raise ValueError("start_method: got 'fork', expected a platform with fork, torch on one thread "
                             "(kdbirl.threads.use_single_thread), CUDA not in use and no Ray connection")
        self._start_method = start_method
        self.started_with: str | None = None
        """How the current (or last) pool's workers started: ``fork`` or ``spawn``."""
        self._niceness = check_int("niceness", niceness, minimum=0)
        self._pool: ProcessPoolExecutor | None = None
        self._suspects: set[str] = set()
        """Tasks that were in flight when a worker died; run one at a time until cleared."""

    def start(self) -> ProcessExecutor:
        """Start the workers now (rather than at the first task) and wait until they are ready."""
        self._get_pool().submit(_ready).result()
        return self

    def run(self, tasks: Sequence[Task], **kwargs: Any) -> list[TaskOutcome]:
        """:meth:`Executor.run`; a pool to be forked is started first."""
        if tasks and self._pool is None and self._method() == "fork":
            # fork before the progress bar exists: tqdm's monitor thread starts with the first bar,
            # and a fork copies only the calling thread (Python 3.12+ warns about forking threads)
            self.start()
        return super().run(tasks, **kwargs)

    def _method(self) -> str:
        if self._start_method == "auto":
            return "fork" if can_fork() else "spawn"
        return self._start_method

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self.started_with = method = self._method()
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context(method),
                                             initializer=_init_worker, initargs=(self._niceness,))
        return self._pool

    def _window(self) -> int:
        return 1 if self._suspects else self.workers

    def _submit(self, task: Task) -> Future:
        return self._get_pool().submit(call_task, task)

    def _wait(self, handles: list[Future]) -> list[Future]:
        return list(wait(handles, return_when=FIRST_COMPLETED).done)

    def _outcome(self, handle: Future, task: Task, *, alone: bool) -> TaskOutcome | None:
        try:
            outcome = handle.result()
        except BrokenProcessPool:
            if self._pool is not None and getattr(self._pool, "_broken", False):
                self._discard_pool(kill=True)
            if not (alone and task.task_id in self._suspects):
                self._suspects.add(task.task_id)
                return None
            outcome = TaskOutcome(task.task_id, error="WorkerDied: the worker process running this task exited "
                                                      "unexpectedly (killed, out of memory or crashed)")
        except Exception as exc:  # noqa: BLE001 - e.g. arguments or a result that cannot be pickled
            outcome = TaskOutcome(task.task_id, error=f"{type(exc).__name__}: {exc}")
        self._suspects.discard(task.task_id)
        return outcome

    def _abort(self, handles: list[Future]) -> None:
        for f in handles:
            f.cancel()
        self._discard_pool(kill=True)

    def _discard_pool(self, *, kill: bool) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if kill:
            # Python 3.11's pool has no public terminate (3.14 adds terminate_workers); its
            # process table is the only handle on the workers.
            procs = list((getattr(pool, "_processes", None) or {}).values())
            for proc in procs:
                if proc.is_alive():
                    proc.terminate()
            for proc in procs:
                proc.join(timeout=5)
        # waiting lets the pool's manager thread see the dead workers and release its queues
        pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        self._discard_pool(kill=False)
