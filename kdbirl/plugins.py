"""One registry shape for everything users plug in by name: methods
(:mod:`kdbirl.methods`, entry-point group ``kdbirl.methods``) and environments
(:mod:`kdbirl.envs.registry`, group ``kdbirl.envs``).

Names registered in code take precedence; entry points are listed without
being imported and loaded on first use.
"""
from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any, Generic, TypeVar

import pydantic

T = TypeVar("T")


class PluginRegistry(Generic[T]):
    """Classes by name, from :meth:`register` or an entry-point ``group``.

    Args:
        group: the entry-point group.
        unknown: the ``ValueError`` message for an unknown name, from ``(name, available names)``.
    """

    def __init__(self, group: str, unknown: Callable[[str, list[str]], str]) -> None:
        self.group, self._unknown = group, unknown
        self._items: dict[str, T] = {}

    def register(self, name: str, item: T) -> None:
        self._items[name] = item

    def _entry_points(self) -> dict:
        return {ep.name: ep for ep in entry_points(group=self.group)}

    def available(self) -> list[str]:
        """Registered names (entry points are listed, not imported)."""
        return sorted(set(self._items) | set(self._entry_points()))

    def get(self, name: str) -> T:
        """The item registered as ``name`` (an entry point is imported on first use).

        Raises:
            ValueError: ``name`` is unknown, or its entry point fails to import (naming it).
        """
        if name not in self._items:
            eps = self._entry_points()
            if name not in eps:
                raise ValueError(self._unknown(name, self.available()))
            try:
                self._items[name] = eps[name].load()
            except Exception as exc:  # a broken plug-in is named in one line (as report sections are)
                raise ValueError(f"{self.group}: entry point {name!r} ({eps[name].value}) failed to load: "
                                 f"{type(exc).__name__}: {exc}") from exc
        return self._items[name]


M = TypeVar("M", bound=pydantic.BaseModel)


def settings_of(model: type[M], settings: M | dict[str, Any] | None) -> M:
    """A plug-in's settings: an instance of its ``Settings`` ``model``, or a mapping validated by it."""
    if settings is None:
        settings = {}
    if isinstance(settings, dict):
        settings = model(**settings)
    if not isinstance(settings, model):
        raise ValueError(f"settings: got {type(settings).__name__}, expected {model.__name__}")
    return settings
