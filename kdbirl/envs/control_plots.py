"""Maps of per-state values of a control task over its 2-D state space (matplotlib; plotting code only).

A control task's run record carries ``state_grid`` (:func:`kdbirl.envs.control_eval.control_study`):
the node coordinates along each dimension (``axes``) and the model state of every node
(``node_state``, flat index ``i * len(axes[1]) + j``; ``-1`` for the goal region, drawn blank).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize


class ControlPlotter:
    """Draws ``values [S]`` as an image over (first coordinate across, second up).

    Args:
        axes: the node coordinates of the two dimensions.
        node_state: ``[len(axes[0]) * len(axes[1])]`` model state of each node, ``-1`` for none.
        labels: the axis labels.
    """

    kind = "control"

    def __init__(self, axes: Sequence[Sequence[float]], node_state: Sequence[int],
                 labels: tuple[str, str] = ("position", "velocity")) -> None:
        self.x, self.y = np.asarray(axes[0], dtype=float), np.asarray(axes[1], dtype=float)
        self.node_state = np.asarray(node_state, dtype=int).reshape(self.x.size, self.y.size)
        self.labels = labels

    def image(self, values: Sequence[float]) -> np.ndarray:
        """``[len(axes[1]), len(axes[0])]`` the values at the nodes (NaN at goal nodes)."""
        v = np.asarray(values, dtype=float)
        out = np.where(self.node_state >= 0, v[np.clip(self.node_state, 0, None)], np.nan)
        return out.T

    def draw(self, ax: Axes, values: Sequence[float], *, title: str, cmap: str = "viridis",
             norm: Normalize | None = None, colorbar: bool = True) -> ScalarMappable:
        dx, dy = (self.x[1] - self.x[0]) / 2, (self.y[1] - self.y[0]) / 2
        img = ax.imshow(self.image(values), origin="lower", aspect="auto", cmap=cmap, norm=norm,
                        interpolation="nearest",
                        extent=(self.x[0] - dx, self.x[-1] + dx, self.y[0] - dy, self.y[-1] + dy))
        if colorbar:
            ax.figure.colorbar(img, ax=ax, fraction=0.046, pad=0.04)
        ax.set_xlabel(self.labels[0])
        ax.set_ylabel(self.labels[1])
        ax.set_title(title, fontsize=9)
        return img


def control_plotter(run: Mapping[str, Any]) -> ControlPlotter | None:
    """A :class:`ControlPlotter` for a run record with a 2-D ``state_grid``, else None."""
    grid = run.get("state_grid")
    if not grid or len(grid.get("axes", ())) != 2:
        return None
    return ControlPlotter(grid["axes"], grid["node_state"])
