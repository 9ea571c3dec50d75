"""Summaries of the benchmarks' timings."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def percentile(values: Sequence[float], q: float) -> float:
    """The `q`-th percentile of `values` (NumPy's linear interpolation); NaN when there are none,
    so a phase that timed nothing reads as such in the table instead of failing the run."""
    return float(np.percentile(values, q)) if len(values) else float("nan")
