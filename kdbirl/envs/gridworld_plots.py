"""Gridworld maps: per-state values drawn on the grid (matplotlib; imported only by plotting code).

Maps are drawn with ``x`` across and ``y`` up (origin lower left); state ``s`` sits at the
cell ``state_coords[s] = (x, y)``, i.e. ``s = x * size + y`` for :func:`kdbirl.envs.gridworld_model`.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize

CELL_LABEL_MAX_SIDE = 6
"""Grids with at most this many cells a side get each cell's value written in."""


def grid_array(values: Sequence[float], coords: Sequence[Sequence[int]]) -> np.ndarray:
    """``[size_y, size_x]`` array with ``values[s]`` at ``[y, x]`` of ``coords[s] = (x, y)`` (NaN elsewhere)."""
    xy = np.asarray(coords, dtype=int)
    out = np.full((xy[:, 1].max() + 1, xy[:, 0].max() + 1), np.nan)
    out[xy[:, 1], xy[:, 0]] = np.asarray(values, dtype=float)
    return out


class GridPlotter:
    """Draws per-state values of a Gridworld run as a map.

    Args:
        coords: ``[S, 2]`` the ``(x, y)`` cell of each state.
    """

    kind = "grid"

    def __init__(self, coords: Sequence[Sequence[int]]) -> None:
        self.coords = [tuple(int(v) for v in c) for c in coords]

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
        """Draw ``values [S]`` on ``ax``; returns the image (for a shared colorbar).

        Args:
            ax: the axes.
            values: one value per state.
            title: the panel title.
            cmap: colour map name.
            norm: colour scale (default: the values' range).
            colorbar: draw a colorbar beside this panel.
        """
        grid = grid_array(values, self.coords)
        ny, nx = grid.shape
        img = ax.imshow(grid, origin="lower", cmap=cmap, norm=norm, interpolation="nearest")
        if colorbar:
            ax.figure.colorbar(img, ax=ax, fraction=0.046, pad=0.04)
        ax.set_xticks(range(nx))
        ax.set_yticks(range(ny))
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_title(title, fontsize=9)
        if max(nx, ny) <= CELL_LABEL_MAX_SIDE:
            _label_cells(ax, img, grid)
        return img


def _label_cells(ax: Axes, img: Any, grid: np.ndarray) -> None:
    for y in range(grid.shape[0]):
        for x in range(grid.shape[1]):
            v = grid[y, x]
            if math.isfinite(v):
                r, g, b, _ = img.cmap(img.norm(v))
                dark = 0.299 * r + 0.587 * g + 0.114 * b < 0.5  # perceived luminance of the cell
                ax.text(x, y, f"{v:.2g}", ha="center", va="center", fontsize=7, color="white" if dark else "black")


def grid_plotter(run: Mapping[str, Any]) -> GridPlotter | None:
    """A :class:`GridPlotter` for a run record that has ``state_coords`` (an ``[x, y]`` per state), else None."""
    coords = run.get("state_coords")
    if not coords or any(len(c) != 2 for c in coords):
        return None
    return GridPlotter(coords)
