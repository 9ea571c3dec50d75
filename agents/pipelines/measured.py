"""The measured results that code reads, kept as data under docs/results/ (never as constants).

- `over-seeds.json`: per-seed averages the paper's orderings over seeds are checked on
  (`bench.paper.orderings_over_seeds`): each discrete game's run at seed 0 (its table in
  docs/results.md), Gopher's students from more demo steps, the racer's runs;
- `{game}-seeds/seed-N.json`: a `reproduce` job's result at seed N (`humanlike jobs show ID
  --json`);
- `apple-data-sizes.csv`: behaviour cloning's and a hybrid's gap to each demonstrator style
  against the demo frames (`bench.paper.imitation_data_sizes`);
- `gopher-rates.json`: ALE's and Stable-Baselines3's env steps per second on Gopher, which price
  the paper's budget (`agents.pipelines.reports.paper_budget_note`).

Torch-free: the web process reads them (`agents.pipelines.data_sizes`' warnings).
"""

from __future__ import annotations

import csv
import json
from functools import cache
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parents[2] / "docs" / "results"
OVER_SEEDS = RESULTS_DIR / "over-seeds.json"
GOPHER_RATES = RESULTS_DIR / "gopher-rates.json"
APPLE_DATA_SIZES = RESULTS_DIR / "apple-data-sizes.csv"

SeedAverages = dict[int, float]
"""An agent's average over its scored episodes, per seed."""


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"measured results missing: {path} (docs/results/)") from None


@cache
def results_json(path: Path) -> dict[str, Any]:
    """A results file of JSON."""
    data: dict[str, Any] = json.loads(_read(path))
    return data


def over_seeds(path: Path = OVER_SEEDS) -> dict[str, Any]:
    """The per-seed figures of `over-seeds.json`, by game."""
    return results_json(path)


def seed_job_files(game: str) -> list[Path]:
    """The `reproduce` jobs of `game` at seeds past 0 kept under docs/results/ (seed order)."""
    files = (RESULTS_DIR / f"{game}-seeds").glob("seed-*.json")
    return sorted(files, key=lambda path: int(path.stem.removeprefix("seed-")))


def discrete_seed_averages(
    seed_0: dict[str, float], job_files: list[Path], hybrid_alpha: float
) -> dict[str, SeedAverages]:
    """Per-seed averages of a discrete game's agents (`demonstrator`, `teacher`, `bc`,
    `hybrid`): seed 0 from its table, the others from `reproduce` results, the hybrid being each
    run's student at `hybrid_alpha`. A job that has not succeeded is refused, naming its file."""
    averages: dict[str, SeedAverages] = {name: {0: value} for name, value in seed_0.items()}
    for path in job_files:
        job = json.loads(_read(path))
        if job.get("status") != "succeeded":
            raise ValueError(f"{path}: job {job.get('id')} is {job.get('status')}, not succeeded")
        seed = int(job["params"]["seed"])
        for row in job["result"]["agents"]:
            if row["agent"] != "hybrid":
                averages.setdefault(row["agent"], {})[seed] = float(row["average"])
        for student in job["result"]["students"]:
            if student["alpha"] == hybrid_alpha:
                averages.setdefault("hybrid", {})[seed] = float(student["average"])
    return averages


def csv_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a results CSV."""
    return list(csv.DictReader(_read(path).splitlines()))
