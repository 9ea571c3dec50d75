"""Where the bench reads and writes, whatever the working directory it is started from."""

from __future__ import annotations

from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS_MD = PROJECT_ROOT / "docs" / "benchmarks.md"
"""The engineering benchmarks' document (`bench.perf`), one `## ` section per script."""
RESULTS_MD = PROJECT_ROOT / "docs" / "results.md"
"""The paper's reproductions' document (`bench.paper`), one `## ` section per game."""
RESULTS_DIR = PROJECT_ROOT / "docs" / "results"
"""The measured data the documents quote and the scripts read back: CSV, JSON, figures."""
BENCH_OUT = PROJECT_ROOT / "bench" / "out"
"""Trained policies and scratch files of the runs (not committed)."""
