"""Numbers as the report prints and draws them: three significant digits, spreads over seeds.

Tables print ``mean ± sample std`` (:func:`mean_pm_std`); figures draw the spread as the
median with the interquartile range and the per-seed points (:func:`median_iqr`), never
a symmetric band that can run through impossible values (an EVD below zero).
"""
from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


def fmt(x: float) -> str:
    """Three significant digits; ``0`` for (signed) zero."""
    if not math.isfinite(x):
        return str(x)
    return "0" if x == 0 else f"{x:.3g}"


def value_text(v: Any) -> str:
    """A config value as text: whole floats without the ``.0``."""
    return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)


def finite(values: Sequence[float | None]) -> list[float]:
    """The finite values, as floats (missing and non-finite ones left out)."""
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def mean(values: Sequence[float | None]) -> float:
    """Mean of the finite values; NaN for none."""
    ok = finite(values)
    return statistics.fmean(ok) if ok else math.nan


def mean_pm_std(values: Sequence[float | None]) -> str:
    """``"mean ± std"`` over seeds (sample std, 3 significant digits).

    One value gives just the mean; missing or non-finite values are left
    out and counted (``"2 ± 1.41 (2/3 finite)"``); none at all gives ``"—"``.
    """
    ok = finite(values)
    if not ok:
        return "—"
    text = fmt(ok[0]) if len(ok) == 1 else f"{fmt(statistics.fmean(ok))} ± {fmt(statistics.stdev(ok))}"
    return text if len(ok) == len(values) else f"{text} ({len(ok)}/{len(values)} finite)"


@dataclass(frozen=True)
class Spread:
    """Median and interquartile range of the finite values over seeds (all NaN for none)."""

    median: float
    q1: float
    """25th percentile (linear interpolation), never below the smallest value."""
    q3: float
    """75th percentile, never above the largest value."""
    points: tuple[float, ...]
    """The finite values themselves, for per-seed dots."""


def median_iqr(values: Sequence[float | None]) -> Spread:
    """The :class:`Spread` of ``values``: whiskers inside the data's range by construction."""
    ok = finite(values)
    if not ok:
        return Spread(math.nan, math.nan, math.nan, ())
    q1, med, q3 = (float(q) for q in np.percentile(ok, [25, 50, 75]))
    return Spread(med, q1, q3, tuple(ok))
