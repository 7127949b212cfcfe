"""How an environment draws per-state values (rewards, posterior means, occupancies) in figures.

The report draws every per-state quantity through a *state plotter*: an object with a
``draw(ax, values, *, title, cmap="viridis", norm=None, colorbar=True) -> mappable``
method. :func:`state_plotter` asks each registered factory in turn whether it can draw a
run record (a ``results.json`` run) and returns the first plotter it gets; the Gridworld's
(:mod:`kdbirl.envs.gridworld_plots`, for runs with ``state_coords``) and a control
task's (:mod:`kdbirl.envs.control_plots`, for runs with ``state_grid``) are built in, and
:class:`IndexPlotter` (values along the state index) draws anything else. A new
environment brings its own::

    from kdbirl.envs.plotting import register_state_plotter

    def ring_plotter(run):
        return RingPlotter(run["ring_angles"]) if "ring_angles" in run else None

    register_state_plotter(ring_plotter)

Imports matplotlib (Agg backend); the core package never imports this module.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import matplotlib

matplotlib.use("Agg")  # files only, never a window; must precede the pyplot import
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.cm import ScalarMappable  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402

from kdbirl.envs.control_plots import control_plotter  # noqa: E402
from kdbirl.envs.gridworld_plots import grid_plotter  # noqa: E402


class StatePlotter(Protocol):
    """Draws one value per state of an environment on a matplotlib axes."""

    def draw(
        self,
        ax: Axes,
        values: Sequence[float],
        *,
        title: str,
        cmap: str = "viridis",
        norm: Normalize | None = None,
        colorbar: bool = True,
    ) -> ScalarMappable: ...


PlotterFactory = Callable[[Mapping[str, Any]], "StatePlotter | None"]
"""``factory(run) -> plotter or None``: a plotter for a ``results.json`` run record, if it can draw it."""

_FACTORIES: list[PlotterFactory] = [grid_plotter, control_plotter]
_BUILT_IN = (grid_plotter, control_plotter)


def register_state_plotter(factory: PlotterFactory) -> None:
    """Add ``factory``; it is asked before the ones registered earlier (and the built-in ones)."""
    if not callable(factory):
        raise ValueError(f"factory: got {factory!r}, expected a callable run -> plotter or None")
    if factory not in _FACTORIES:
        _FACTORIES.insert(0, factory)


def unregister_state_plotter(factory: PlotterFactory) -> None:
    """Remove a factory added by :func:`register_state_plotter` (a no-op if it is not there)."""
    if factory in _FACTORIES and factory not in _BUILT_IN:
        _FACTORIES.remove(factory)


class IndexPlotter:
    """Any environment: values drawn as a strip of cells along the state index ``0 .. S-1``."""

    kind = "index"

    def draw(
        self,
        ax: Axes,
        values: Sequence[float],
        *,
        title: str,
        cmap: str = "viridis",
        norm: Normalize | None = None,
        colorbar: bool = True,
    ) -> ScalarMappable:
        strip = np.asarray(values, dtype=float)[None, :]
        img = ax.imshow(strip, aspect="auto", cmap=cmap, norm=norm, interpolation="nearest")
        if colorbar:
            ax.figure.colorbar(img, ax=ax, fraction=0.046, pad=0.04)
        ax.set_yticks([])
        ax.set_xlabel("state index")
        ax.set_title(title, fontsize=9)
        return img


def state_plotter(run: Mapping[str, Any]) -> StatePlotter:
    """The plotter for a run record: the first registered factory's, else :class:`IndexPlotter`."""
    for factory in _FACTORIES:
        plotter = factory(run)
        if plotter is not None:
            return plotter
    return IndexPlotter()
