"""The section registry: what each part of the report needs from the results, and where it writes.

A section is a small class with a ``name``, an ``order`` (its place in the report), an
``applies`` test on what the results *hold* (a reward family, a record such as ``grid``
in a method's result, a sweep, a study's key) and a ``render`` that returns markdown
lines, saving its figures through the :class:`ReportContext`. Two kinds:

- :class:`ExperimentSection`: a part of each experiment's section (``## Experiment ...``);
- :class:`OverviewSection`: a part of the report's opening, across all experiments.

Sections register with :func:`register_section` (usable as a class decorator); a
section registered under an existing name replaces it. Installed packages add sections
through the entry-point group ``kdbirl.report_sections`` (each entry point names a
section class or instance), loaded the first time the report asks for its sections.
"""
from __future__ import annotations

from collections.abc import Sequence
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

from kdbirl.report.figures import save_png

if TYPE_CHECKING:
    import matplotlib.pyplot as plt

    from kdbirl.report.results import Experiment

ENTRY_POINT_GROUP = "kdbirl.report_sections"


class ReportContext:
    """Where sections put their figures, and how the report links to them.

    Args:
        figure_dir: the folder figures are written to (a fresh one while the report is built).
        link_dir: the folder name ``report.md`` links figures under (``"figures"``).
    """

    def __init__(self, figure_dir: Path, link_dir: str = "figures") -> None:
        self.figure_dir, self.link_dir = Path(figure_dir), link_dir
        self.names: list[str] = []
        self._once: set[str] = set()

    def save(self, fig: plt.Figure, name: str) -> str:
        """Write ``fig`` as ``name`` (``"fig1_lin.png"``) and return its link relative to ``report.md``.

        Raises:
            ValueError: ``name`` was already written in this report (two sections claimed one file).
        """
        if name in self.names or "/" in name or not name.endswith(".png"):
            raise ValueError(f"name: got {name!r}, expected a new file name ending in .png")
        save_png(fig, self.figure_dir / name)
        self.names.append(name)
        return f"{self.link_dir}/{name}"

    def image(self, fig: plt.Figure, name: str, alt: str) -> str:
        """:meth:`save` and return the markdown image line ``![alt](figures/name)``."""
        return f"![{alt}]({self.save(fig, name)})"

    def once(self, key: str, lines: Sequence[str]) -> list[str]:
        """``lines`` the first time ``key`` is asked for in this report, else nothing (shared headings)."""
        if key in self._once:
            return []
        self._once.add(key)
        return list(lines)


class _Section:
    name: ClassVar[str] = ""
    order: ClassVar[int] = 100


class ExperimentSection(_Section):
    """A part of every experiment's section that can render it (see the module docstring)."""

    def applies(self, exp: Experiment) -> bool:
        """Whether ``exp``'s results hold what this section renders."""
        raise NotImplementedError

    def check(self, exp: Experiment) -> None:
        """Raise ``ValueError`` naming the key if ``exp``'s results are malformed for this section.

        Called for every applicable section before anything is written; the default checks nothing.
        """

    def render(self, exp: Experiment, ctx: ReportContext) -> list[str]:
        """Markdown lines (figures saved through ``ctx``)."""
        raise NotImplementedError


class OverviewSection(_Section):
    """A part of the report's opening, drawn from all experiments at once."""

    def applies(self, exps: Sequence[Experiment]) -> bool:
        raise NotImplementedError

    def render(self, exps: Sequence[Experiment], ctx: ReportContext) -> list[str]:
        raise NotImplementedError


_REGISTRY: dict[str, _Section] = {}
_entry_points_loaded = False
S = TypeVar("S")


def register_section(section: S) -> S:
    """Register a section class (instantiated without arguments) or instance; returns it unchanged.

    Raises:
        ValueError: not an :class:`ExperimentSection` or :class:`OverviewSection`, or without a name.
    """
    instance: Any = section() if isinstance(section, type) else section
    if not isinstance(instance, (ExperimentSection, OverviewSection)) or not instance.name:
        raise ValueError(f"section: got {section!r}, expected an ExperimentSection or OverviewSection "
                         "(class or instance) with a non-empty name")
    _REGISTRY[instance.name] = instance
    return section


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            register_section(ep.load())
        except Exception as exc:  # a broken plug-in is named, not silently skipped
            raise ValueError(f"{ENTRY_POINT_GROUP}: entry point {ep.name!r} ({ep.value}) failed to load: {exc}") \
                from exc


def experiment_sections() -> list[ExperimentSection]:
    """The registered experiment sections in report order (``order``, then ``name``)."""
    _load_entry_points()
    found = [s for s in _REGISTRY.values() if isinstance(s, ExperimentSection)]
    return sorted(found, key=lambda s: (s.order, s.name))


def overview_sections() -> list[OverviewSection]:
    """The registered overview sections in report order."""
    _load_entry_points()
    found = [s for s in _REGISTRY.values() if isinstance(s, OverviewSection)]
    return sorted(found, key=lambda s: (s.order, s.name))


def unregister_section(name: str) -> None:
    """Remove the section called ``name`` (a no-op if there is none)."""
    _REGISTRY.pop(name, None)
