"""A keyed, in-process memo of KD-BIRL's fixed costs: training sets and tempering powers.

Why: KD-BIRL's training set (``K`` MDP solves and rollouts) and its tempering
calibration (``J`` simulated experts) do not depend on the expert's data, so a sweep
over, say, ``demos.expert_pairs`` or ``demos.expert_trajectories`` redrew the same set
for every value of a seed (about 40 % of the MountainCar config's time), and two
KD-BIRL variants of one run (``kdbirl`` and ``kdbirl@paper``) drew it twice.

Never stale: a result is stored under a digest (:func:`digest`) of *every* input of
the function that built it (the model or control task, the reward family, the sizes,
the agent, the seed, ...), walked down to the bytes of its tensors. Two calls share
a result only if those inputs are equal value for value, and then the function (a
pure function of them, with its own seeded generator) would have returned the same
result: reuse changes timings, nothing else. An input the walk cannot see through
(an object without state it can read) makes the key ``None``: the value is built and
not stored.

Scope: one process. The memo is used only inside :func:`reusing` (the harness wraps
each run in it), and its entries persist between such blocks, so the serial executor
and each worker of the process and Ray executors reuse what they built before (a
worker's runs of one seed share a set; two workers may each build it once). Sharing
across processes would need the sets on disk; runs are the executors' unit of work,
so a seed's sweep values are not bundled into one task (that would cap the
parallelism at the number of seeds). The memo holds at most ``capacity`` results and
``max_bytes`` of their tensors, least recently used first out; a training set is a few MB at
``l = 64`` and about 40 MB at ``l = 128``.

Across processes: :meth:`FixedCostMemo.snapshot` pickles chosen results once (a
:class:`MemoSnapshot`), which a task carries to its worker, whose memo takes them in
(:meth:`FixedCostMemo.preload`) before it builds anything. ``kdbirl sbc`` does this for an
amortised method (NPE, NLE): it trains in this process and ships the trained network, so a
process pool or Ray trains once per SBC, as the serial run does (``kdbirl/studies/sbc.py``).

Why the digest is written here: ``functools.lru_cache`` needs hashable arguments
(tensors hash by identity, models and configs not at all), and ``joblib.hash``
pickles its input, which writes functions and classes by name only (a changed
agent or reward function would hit a stale entry) and puts a tensor's storage
layout, not just its values, into the key. Walking the values ourselves keeps the
key exactly "equal inputs", which is what makes reuse safe.
"""
from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import pickle
import threading
import time
import types
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import pydantic
import torch

DEFAULT_CAPACITY = 16
"""Results the shared memo keeps (a sweep's seeds times what each run builds, with room)."""
DEFAULT_MAX_BYTES = 512 * 2**20
"""Tensor bytes the shared memo keeps (a training set is about 40 MB at ``l = 128``)."""


class NotDigestible(TypeError):
    """An input whose value :func:`digest` cannot read (its result is not memoised)."""


def digest(*parts: Any) -> str:
    """A SHA-256 hex digest of ``parts`` by value.

    Walks numbers, strings, ``None``, enums, dtypes, tuples and lists, sets and dicts
    (by sorted ``repr``), tensors and NumPy arrays (dtype, shape and bytes), dataclasses,
    pydantic models (their dump), functions (module, name, code, defaults and
    closure), bound methods and ``functools.partial`` (their parts), and other
    objects by class and instance ``__dict__`` (leaving out ``functools.cached_property``
    values, which are derived from the rest). Objects are walked once each (shared
    references and cycles are written as back references).

    Raises:
        NotDigestible: a part (or something inside it) has no readable value.
    """
    h = hashlib.sha256()
    _Walker(h).walk(parts)
    return h.hexdigest()


def try_digest(*parts: Any) -> str | None:
    """:func:`digest`, or ``None`` when a part is not digestible."""
    try:
        return digest(*parts)
    except NotDigestible:
        return None


class _Walker:
    def __init__(self, h: Any) -> None:
        self.h = h
        self.seen: dict[int, int] = {}
        self.keep: list[Any] = []  # holds walked objects so their ids stay unique during the walk

    def put(self, tag: str, data: bytes = b"") -> None:
        self.h.update(tag.encode() + len(data).to_bytes(8, "little") + data)

    def walk(self, obj: Any) -> None:
        if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
            self.put(type(obj).__name__, repr(obj).encode())
        elif isinstance(obj, (torch.dtype, torch.device, enum.Enum)):
            self.put(type(obj).__qualname__, repr(obj).encode())
        elif isinstance(obj, torch.Tensor):
            t = obj.detach().cpu().contiguous()
            self.put("tensor", f"{t.dtype}{tuple(t.shape)}".encode())
            self.put("data", t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(obj, np.ndarray):
            a = np.ascontiguousarray(obj)
            if a.dtype.hasobject:
                raise NotDigestible(f"a NumPy array of Python objects ({a.dtype})")
            self.put("ndarray", f"{a.dtype.str}{a.shape}".encode() + a.tobytes())
        elif isinstance(obj, (tuple, list)):
            self.put(type(obj).__name__, str(len(obj)).encode())
            for item in obj:
                self.walk(item)
        elif isinstance(obj, (set, frozenset)):
            self.put(type(obj).__name__, str(len(obj)).encode())
            for item in sorted(obj, key=repr):
                self.walk(item)
        elif isinstance(obj, dict):
            self.put("dict", str(len(obj)).encode())
            for key in sorted(obj, key=repr):
                self.walk(key)
                self.walk(obj[key])
        elif self._back_reference(obj):
            return
        elif isinstance(obj, pydantic.BaseModel):
            self.put("pydantic", type(obj).__qualname__.encode())
            self.walk(obj.model_dump())
        elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            self.put("dataclass", _qualname(type(obj)))
            self.walk({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
        elif isinstance(obj, types.MethodType):
            self.put("method")
            self.walk(obj.__self__)
            self.walk(obj.__func__)
        elif isinstance(obj, functools.partial):
            self.put("partial")
            self.walk((obj.func, obj.args, obj.keywords))
        elif isinstance(obj, types.FunctionType):
            code = obj.__code__
            self.put("function", _qualname(obj) + code.co_code)
            self.walk((code.co_consts, code.co_names, obj.__defaults__, obj.__kwdefaults__,
                       [_cell(c) for c in obj.__closure__ or ()]))
        elif isinstance(obj, (type, types.BuiltinFunctionType, types.ModuleType)):
            self.put("named", _qualname(obj))
        elif isinstance(obj, types.CodeType):
            self.put("code", obj.co_code)
            self.walk((obj.co_consts, obj.co_names))
        elif hasattr(obj, "__dict__"):
            cls = type(obj)
            self.put("object", _qualname(cls))
            self.walk({k: v for k, v in vars(obj).items()
                       if not isinstance(getattr(cls, k, None), functools.cached_property)})
        else:
            raise NotDigestible(f"{type(obj).__qualname__} has no readable value")

    def _back_reference(self, obj: Any) -> bool:
        """Write a reference to an object walked before (and say so), or register it."""
        index = self.seen.get(id(obj))
        if index is not None:
            self.put("ref", str(index).encode())
            return True
        self.seen[id(obj)] = len(self.seen)
        self.keep.append(obj)
        return False


def tensor_bytes(value: Any) -> int:
    """Bytes of the tensors in ``value`` (through dataclass fields, tuples, lists and dicts)."""
    if isinstance(value, torch.Tensor):
        return value.numel() * value.element_size()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = [getattr(value, f.name) for f in dataclasses.fields(value)]
    elif isinstance(value, dict):
        value = list(value.values())
    if isinstance(value, (tuple, list)):
        return sum(tensor_bytes(v) for v in value)
    return 0


def _cell(cell: Any) -> Any:
    try:
        return cell.cell_contents
    except ValueError:  # an empty cell (a closure variable not yet assigned)
        return "<empty cell>"


def _qualname(obj: Any) -> bytes:
    return f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', repr(obj))}".encode()


@dataclass(frozen=True)
class Memoised:
    """What :meth:`FixedCostMemo.get_or_build` returns."""

    value: Any
    built_s: float
    """Seconds the value took to build (now, or when it was stored)."""
    reused: bool
    """Whether it came from the memo."""


class FixedCostMemo:
    """A least-recently-used store of built results by key (thread-safe).

    Args:
        capacity: results kept (``>= 1``).
        max_bytes: tensor bytes kept (:func:`tensor_bytes`); the least recently used
            results go first, and one larger than this is not kept at all.
    """

    def __init__(self, capacity: int = DEFAULT_CAPACITY, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        for name, value in (("capacity", capacity), ("max_bytes", max_bytes)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}: got {value!r}, expected an integer >= 1")
        self.capacity, self.max_bytes = capacity, max_bytes
        self._entries: OrderedDict[tuple[str, str], tuple[Any, float, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self._recorders: list[set[tuple[str, str]]] = []
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def nbytes(self) -> int:
        """Tensor bytes of the results kept."""
        return self._bytes

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self._bytes = self.hits = self.misses = 0

    def get_or_build(self, kind: str, key: str | None, build: Callable[[], Any]) -> Memoised:
        """The value stored under ``(kind, key)``, or ``build()`` (stored unless ``key`` is ``None``)."""
        if key is not None:
            with self._lock:
                for keys in self._recorders:
                    keys.add((kind, key))
                entry = self._entries.get((kind, key))
                if entry is not None:
                    self._entries.move_to_end((kind, key))
                    self.hits += 1
                    return Memoised(entry[0], entry[1], True)
        t0 = time.perf_counter()
        value = build()
        seconds = time.perf_counter() - t0
        if key is not None:
            size = tensor_bytes(value)
            with self._lock:
                self.misses += 1
                if size <= self.max_bytes:
                    old = self._entries.pop((kind, key), None)
                    self._bytes += size - (old[2] if old else 0)
                    self._entries[(kind, key)] = (value, seconds, size)
                while len(self._entries) > self.capacity or self._bytes > self.max_bytes:
                    self._bytes -= self._entries.popitem(last=False)[1][2]
        return Memoised(value, seconds, False)

    @contextmanager
    def recording(self) -> Iterator[set[tuple[str, str]]]:
        """Collect, inside the block, the ``(kind, key)`` of every result asked for (built or
        reused; from any thread), e.g. to :meth:`snapshot` what one fit needed."""
        keys: set[tuple[str, str]] = set()
        with self._lock:
            self._recorders.append(keys)
        try:
            yield keys
        finally:
            with self._lock:
                self._recorders.remove(keys)

    def snapshot(self, keys: Iterable[tuple[str, str]]) -> MemoSnapshot:
        """The results stored under ``keys`` (those still kept; others are left out), pickled once."""
        with self._lock:
            entries = [(kind, key, *self._entries[kind, key][:2]) for kind, key in sorted(set(keys))
                       if (kind, key) in self._entries]
        return MemoSnapshot(tuple((kind, key) for kind, key, *_ in entries),
                            pickle.dumps(entries, protocol=pickle.HIGHEST_PROTOCOL))

    def preload(self, snapshot: MemoSnapshot) -> int:
        """Store the results of ``snapshot`` this memo lacks (unpickled only if it lacks any), as if
        built here, with the seconds they took to build where they were built.

        Returns:
            How many were added (0 when every one was here already).
        """
        with self._lock:
            if all(k in self._entries for k in snapshot.keys):
                return 0
        added = 0
        for kind, key, value, seconds in snapshot.entries():
            size = tensor_bytes(value)
            with self._lock:
                if (kind, key) in self._entries or size > self.max_bytes:
                    continue
                self._entries[(kind, key)] = (value, seconds, size)
                self._bytes += size
                added += 1
                while len(self._entries) > self.capacity or self._bytes > self.max_bytes:
                    self._bytes -= self._entries.popitem(last=False)[1][2]
        return added


@dataclass(frozen=True)
class MemoSnapshot:
    """Results of a :class:`FixedCostMemo`, pickled once, for the memo of another process.

    Made by :meth:`FixedCostMemo.snapshot`, taken in by :meth:`FixedCostMemo.preload`. Pickle is
    the channel itself: the executors already pickle every task and result between this process
    and its own workers (``concurrent.futures``, Ray's cloudpickle), and a trained sbi network is
    an object graph (flow, prior, transforms), not a state dict. The bytes are made in this
    process for its workers and never read from a file or from a user. Pickled once as bytes, a
    snapshot costs each task a copy, and each worker one unpickling (:meth:`~FixedCostMemo.preload`
    skips it when the worker holds the results already, e.g. a forked one).
    """

    keys: tuple[tuple[str, str], ...]
    """``(kind, key)`` of the results inside."""
    payload: bytes

    def entries(self) -> list[tuple[str, str, Any, float]]:
        """``(kind, key, value, seconds to build)`` of every result."""
        return pickle.loads(self.payload)  # noqa: S301 - this process's own bytes (see the class docstring)

    def __len__(self) -> int:
        return len(self.keys)


SHARED = FixedCostMemo()
"""The process's memo, used inside :func:`reusing`."""
_active = threading.local()


def active_memo() -> FixedCostMemo | None:
    """The memo of the innermost :func:`reusing` block of this thread, or ``None``."""
    return getattr(_active, "memo", None)


@contextmanager
def reusing(memo: FixedCostMemo | None = None) -> Iterator[FixedCostMemo]:
    """Reuse KD-BIRL's training sets and tempering powers inside this block.

    Args:
        memo: where results are kept; default the process's :data:`SHARED` memo
            (whose entries outlive the block, so later blocks reuse them).
    """
    previous = active_memo()
    _active.memo = SHARED if memo is None else memo
    try:
        yield _active.memo
    finally:
        _active.memo = previous


def memoised(kind: str, key_parts: tuple[Any, ...], build: Callable[[], Any]) -> Memoised:
    """``build()`` through the active memo (keyed by :func:`digest` of ``key_parts``), or
    directly outside :func:`reusing`. The key also holds torch's default dtype."""
    memo = active_memo()
    if memo is None:
        t0 = time.perf_counter()
        value = build()
        return Memoised(value, time.perf_counter() - t0, False)
    return memo.get_or_build(kind, try_digest(torch.get_default_dtype(), *key_parts), build)


__all__ = ["DEFAULT_CAPACITY", "DEFAULT_MAX_BYTES", "FixedCostMemo", "MemoSnapshot", "Memoised", "NotDigestible", "SHARED", "active_memo", "digest",
           "memoised", "reusing", "tensor_bytes", "try_digest"]
