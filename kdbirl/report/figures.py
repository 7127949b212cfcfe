"""Figure plumbing shared by the sections: the Agg backend, PNG writing, panel letters, shared scales.

Every figure is rendered to memory and written atomically under the report's (fresh)
figure folder, so a section only builds a matplotlib figure and names it.
"""
from __future__ import annotations

import io as _bytes_io
import math
import string
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window; must precede the pyplot import
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402

from kdbirl.io import atomic_write_bytes  # noqa: E402

DPI = 110


def save_png(fig: plt.Figure, path: Path) -> Path:
    """Write ``fig`` to ``path`` as PNG (atomically) and close it."""
    buf = _bytes_io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=DPI)
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def letter(i: int) -> str:
    """Panel label: ``a`` to ``z``, then numbers."""
    return string.ascii_lowercase[i] if i < 26 else str(i + 1)


def shared_norm(arrays: Sequence[Sequence[float]], *, vmin: float | None = None) -> Normalize:
    """One colour scale over the finite values of all ``arrays`` (``vmin`` fixes the low end)."""
    values = np.concatenate([np.asarray(a, dtype=float).ravel() for a in arrays]) if arrays else np.zeros(0)
    values = values[np.isfinite(values)]
    lo = float(values.min()) if values.size else 0.0
    hi = float(values.max()) if values.size else 1.0
    lo = lo if vmin is None else vmin
    if not hi > lo:  # a constant map still needs a scale of positive width
        hi = lo + (abs(lo) if lo != 0 and math.isfinite(lo) else 1.0)
    return Normalize(vmin=lo, vmax=hi)
