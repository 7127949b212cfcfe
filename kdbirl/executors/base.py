"""The executor interface: run many independent tasks, collect their outcomes
in task order, report each failure with its task id and error.

A :class:`Task` names a module-level function (importable in a fresh process,
so that spawned workers and Ray workers can find it) and its arguments. An
:class:`Executor` runs a list of tasks and returns one :class:`TaskOutcome`
per task, in the order of the tasks, whatever order they finished in. A task
that raises (or whose worker dies) becomes a failed outcome; the other tasks
still run. ``on_done`` is called in the calling process as each task ends, so
a caller can save finished work at once (the harness writes ``runs/<id>.json``
there, atomically): workers never write files, so a Ctrl-C that stops them
leaves nothing half-written.

Progress is one tqdm bar over all tasks with finished / running / failed
counts, never one bar per worker.
"""
from __future__ import annotations

import os
import threading
import traceback
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from tqdm.auto import tqdm

from kdbirl.validate import check_int


@dataclass(frozen=True)
class Task:
    """One independent unit of work."""

    task_id: str
    """Unique within one :meth:`Executor.run` call; failures are reported under it."""
    fn: Callable[..., Any]
    """A module-level function (workers import it by name)."""
    args: tuple[Any, ...] = ()
    kwargs: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TaskOutcome:
    """What became of one task: its value, or the error that stopped it."""

    task_id: str
    value: Any = None
    error: str | None = None
    """``"ExceptionType: message"`` when the task failed, else ``None``."""
    traceback: str | None = None
    """The worker-side traceback of a failure (for logs; not shown by default)."""

    @property
    def ok(self) -> bool:
        return self.error is None


class TaskFailures(RuntimeError):
    """Some tasks failed; ``failures`` holds their outcomes (id and error)."""

    def __init__(self, failures: Sequence[TaskOutcome], total: int) -> None:
        self.failures, self.total = list(failures), total
        lines = "; ".join(f"{f.task_id}: {f.error}" for f in self.failures)
        super().__init__(f"{len(self.failures)} of {total} tasks failed: {lines}")


def raise_failures(outcomes: Sequence[TaskOutcome]) -> list[Any]:
    """The values of ``outcomes`` in order, or :class:`TaskFailures` if any failed."""
    failed = [o for o in outcomes if not o.ok]
    if failed:
        raise TaskFailures(failed, len(outcomes))
    return [o.value for o in outcomes]


def call_task(task: Task) -> TaskOutcome:
    """Run one task where it stands (the worker side of every executor).

    Exceptions become a failed outcome; ``KeyboardInterrupt`` and
    ``SystemExit`` are not caught, so an interrupt still stops the run.
    """
    try:
        return TaskOutcome(task.task_id, task.fn(*task.args, **task.kwargs))
    except Exception as exc:  # noqa: BLE001 - every task error is reported, not raised
        return TaskOutcome(task.task_id, error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())


def worker_setup() -> None:
    """Once at the start of every worker process: one torch thread.

    The torch 2.13 MKL trap (``kdbirl/threads.py``) applies in workers too, and
    one thread per worker with one worker per core never oversubscribes.
    """
    from kdbirl.threads import use_single_thread

    use_single_thread()


def available_cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Progress:
    """One tqdm bar over all tasks, with finished / running / failed counts."""

    def __init__(self, total: int, *, desc: str, unit: str, enabled: bool) -> None:
        self.running = self.failed = 0
        self._bar = tqdm(total=total, desc=desc, unit=unit, disable=not enabled)
        self._show()

    def started(self) -> None:
        self.running += 1
        self._show()

    def finished(self, outcome: TaskOutcome) -> None:
        self.running -= 1
        self.failed += not outcome.ok
        self._show()  # before the update, whose redraw shows these counts
        self._bar.update(1)

    def close(self) -> None:
        self._bar.close()

    def _show(self) -> None:
        self._bar.set_postfix_str(f"running={self.running}, failed={self.failed}", refresh=False)


class Executor(ABC):
    """Runs independent tasks; see the module docstring.

    Use as a context manager (or call :meth:`close`) so that pools and Ray
    connections the executor opened are released.
    """

    name: str = "executor"

    def __init__(self, workers: int) -> None:
        self.workers = check_int("workers", workers, minimum=1)

    def run(
        self,
        tasks: Sequence[Task],
        *,
        on_done: Callable[[TaskOutcome], None] | None = None,
        show_progress: bool = True,
        desc: str = "tasks",
        unit: str = "task",
    ) -> list[TaskOutcome]:
        """Run ``tasks`` and return their outcomes in task order.

        Args:
            tasks: tasks with distinct ``task_id``.
            on_done: called in this process with each outcome as it ends.
            show_progress: one tqdm bar over all tasks.

        Raises:
            KeyboardInterrupt: after stopping the workers (nothing is returned).
        """
        ids = [t.task_id for t in tasks]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise ValueError(f"tasks: got task id {dup!r} twice, expected distinct ids")
        outcomes: dict[int, TaskOutcome] = {}
        progress = Progress(len(tasks), desc=desc, unit=unit, enabled=show_progress)

        def done(index: int, outcome: TaskOutcome) -> None:
            outcomes[index] = outcome
            progress.finished(outcome)
            if on_done is not None:
                on_done(outcome)

        try:
            if tasks:
                self._run(list(tasks), progress, done)
        finally:
            progress.close()
        return [outcomes[i] for i in range(len(tasks))]

    @abstractmethod
    def _run(self, tasks: list[Task], progress: Progress, done: Callable[[int, TaskOutcome], None]) -> None:
        """Run every task, calling ``progress.started()`` then ``done(index, outcome)`` for each."""

    def close(self) -> None:
        """Release pools and connections (the executor can still be used again)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers})"


class SerialExecutor(Executor):
    """Every task in this process, one after another (the reference)."""

    name = "serial"

    def __init__(self, workers: int = 1) -> None:
        super().__init__(workers)

    def _run(self, tasks: list[Task], progress: Progress, done: Callable[[int, TaskOutcome], None]) -> None:
        for i, task in enumerate(tasks):
            progress.started()
            done(i, call_task(task))


class TaskQueue:
    """The tasks of one :meth:`Executor.run` not yet started, shared by the loops that run them.

    Usually one loop takes from it (:class:`WindowedExecutor`); a Ray executor
    adds a second, its bridge (``kdbirl/executors/ray.py``), in another thread.
    Taking, putting back and finishing a task each hold one lock, so the
    progress bar and the caller's ``on_done`` see one task at a time.
    """

    def __init__(self, count: int, progress: Progress, done: Callable[[int, TaskOutcome], None]) -> None:
        self._pending = deque(range(count))
        self._lock = threading.Lock()
        self._progress, self._done = progress, done

    def take(self) -> int | None:
        """The index of the next task to start (counted as running), or ``None`` if none is left."""
        with self._lock:
            if not self._pending:
                return None
            self._progress.started()
            return self._pending.popleft()

    def put_back(self, index: int) -> None:
        """Return a task that did not end through its own fault (it runs again, first)."""
        with self._lock:
            self._pending.appendleft(index)
            self._progress.running -= 1

    def finish(self, index: int, outcome: TaskOutcome) -> None:
        with self._lock:
            self._done(index, outcome)


class WindowedExecutor(Executor):
    """Shared loop of the pool executors: at most ``workers`` tasks in flight.

    Keeping the window at ``workers`` (rather than submitting everything at
    once) makes the bar's running count true and bounds the memory that
    queued arguments and results hold. Subclasses say how to submit a task,
    wait for any to end, read an outcome and stop what is in flight.
    """

    def _window(self) -> int:
        return self.workers

    def _run(self, tasks: list[Task], progress: Progress, done: Callable[[int, TaskOutcome], None]) -> None:
        self._drain(tasks, TaskQueue(len(tasks), progress, done))

    def _drain(self, tasks: list[Task], queue: TaskQueue) -> None:
        """Run tasks from ``queue`` until it is empty and none of this loop's is in flight."""
        inflight: dict[Any, int] = {}

        def fill() -> None:
            while len(inflight) < self._window():
                i = queue.take()
                if i is None:
                    return
                inflight[self._submit(tasks[i])] = i

        try:
            fill()
            while inflight:
                ended: list[tuple[int, TaskOutcome]] = []
                for handle in self._wait(list(inflight)):
                    i = inflight.pop(handle)
                    outcome = self._outcome(handle, tasks[i], alone=not inflight)
                    if outcome is None:  # lost with its worker pool, not through its own fault: run again
                        queue.put_back(i)
                    else:
                        ended.append((i, outcome))
                # the freed workers get their next tasks before `done` saves these results (the harness
                # writes and fsyncs a file per task: milliseconds a worker would otherwise sit idle)
                fill()
                for i, outcome in ended:
                    queue.finish(i, outcome)
        except BaseException:  # Ctrl-C included: stop the workers, then let it propagate
            self._abort(list(inflight))
            raise

    @abstractmethod
    def _submit(self, task: Task) -> Any:
        """Start ``task`` on a worker; return a handle to wait on."""

    @abstractmethod
    def _wait(self, handles: list[Any]) -> list[Any]:
        """Block until at least one handle has ended; return those that have."""

    @abstractmethod
    def _outcome(self, handle: Any, task: Task, *, alone: bool) -> TaskOutcome | None:
        """The outcome behind an ended handle, or ``None`` to run the task again.

        ``alone``: no other task was in flight with it.
        """

    @abstractmethod
    def _abort(self, handles: list[Any]) -> None:
        """Stop the workers running ``handles`` (on an interrupt or an error)."""
