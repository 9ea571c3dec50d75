"""How many demo frames a distilled student needs, read off the measured data-size curves.

`STUDENT_DEMO_FRAMES` keeps, per game with such measurements, the smallest amount at which
behaviour cloning came within the pipelines' tolerance (`BC_TOLERANCE`) of every demonstrator
style measured (people differ more than the styles do, so the least forgiving style sets it);
on Gopher, where BC came within it at no amount measured, the smallest at which the hybrid beat
the demonstrator on the mean over seeds. Both are computed from the measurements under
docs/results/ (`agents.pipelines.measured`: Apple's data-size curves, Gopher's runs over seeds),
and so is the sentence that says why, shown beside the warning. The console's demo picker warns
when a selection for a student holds fewer frames: the student will likely play worse than the
people it copies, so "BC ≈ human" is not to be expected. A game without such measurements gets
no warning, not a guess.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from statistics import fmean
from typing import Any

from agents.pipelines.measured import (
    APPLE_DATA_SIZES,
    csv_rows,
    discrete_seed_averages,
    over_seeds,
    seed_job_files,
)
from games.gopher import AGENT_FRAME_SKIP as GOPHER_FRAME_SKIP
from games.gopher import FPS as GOPHER_FPS

BC_TOLERANCE = 0.15
"""How close to its demonstrator's average behaviour cloning must score to count as the paper's
"BC ≈ demonstrator" (a relative gap)."""
STYLE_WORDS = {
    "humanlike": "the game's bot",
    "jittery": "a quick, imprecise player",
    "hesitant": "a slow, hesitant player",
}
"""Apple's demonstrator styles (`games.apple.bots.DEMONSTRATOR_STYLES`) in words."""


@dataclass(frozen=True)
class FramesNeeded:
    """The demo frames a game's student needs, and the measurement that says so."""

    game: str
    frames: int
    """Recorded frames (the play env's steps) of the selection."""
    basis: str
    """One sentence of what the curves showed, shown beside the warning."""


def _percent(fraction: float) -> str:
    return f"{abs(fraction) * 100:.0f} %"


def _short(gap: float) -> str:
    return f"{_percent(gap)} {'short' if gap < 0 else 'above'}"


def _listed(parts: list[str]) -> str:
    return parts[0] if len(parts) == 1 else f"{', '.join(parts[:-1])} and {parts[-1]}"


def apple_need(curves: Path = APPLE_DATA_SIZES) -> FramesNeeded | None:
    """Apple's need from its data-size curves (BC, every style measured)."""
    gaps: dict[int, dict[str, float]] = defaultdict(dict)
    for row in csv_rows(curves):
        if float(row["alpha"]) == 0.0:
            gaps[int(row["frames"])][row["style"]] = float(row["gap"])
    styles = set.union(*(set(by_style) for by_style in gaps.values()))
    sizes = sorted(size for size, by_style in gaps.items() if set(by_style) == styles)
    within = [size for size in sizes if max(map(abs, gaps[size].values())) <= BC_TOLERANCE]
    if not within:
        return None
    needed = within[0]
    basis = (
        f"on Apple, behaviour cloning came within {_percent(BC_TOLERANCE)} of all {len(styles)} "
        f"demonstrator styles measured only from {needed:,} frames"
    )
    smaller = [size for size in sizes if size < needed]
    if smaller:
        below = gaps[smaller[-1]]
        shortfalls = [
            f"{_short(gap)} of {STYLE_WORDS.get(style, style)}"
            for style, gap in sorted(below.items(), key=lambda item: abs(item[1]))
        ]
        basis += f"; at {smaller[-1]:,} it was {_listed(shortfalls)}"
    return FramesNeeded("apple", needed, f"{basis} (docs/results.md, Imitation across data sizes)")


def gopher_need(measured: dict[str, Any] | None = None) -> FramesNeeded | None:
    """Gopher's need from its runs over seeds (`over_seeds()["gopher"]` and the reproduce jobs
    of seeds past 0): the hybrid's means against the bot's."""
    data = over_seeds()["gopher"] if measured is None else measured
    alpha = float(data["hybrid_alpha"])
    table = discrete_seed_averages(data["seed_0"], seed_job_files("gopher"), alpha)
    bot = fmean(table["demonstrator"].values())
    means: dict[str, dict[int, float]] = defaultdict(dict)
    recipe_steps = int(data["recipe_demo_steps"])
    for student in ("hybrid", "bc"):
        means[student][recipe_steps] = fmean(table[student].values())
    for row in data["more_demos"]:
        means[row["student"]][int(row["demo_steps"])] = fmean(row["averages"])
    beating = sorted(steps for steps, mean in means["hybrid"].items() if mean > bot)
    if not beating:
        return None
    steps = beating[0]
    frames = steps * GOPHER_FRAME_SKIP
    seeds = len(table["demonstrator"])
    basis = (
        f"on Gopher, the hybrid student (α = {alpha:g}) beat the game's bot on the mean over "
        f"{seeds} seeds only from {steps:,} agent steps of demos ({frames:,} frames, "
        f"{frames / GOPHER_FPS / 3600:.1f} h of play at {GOPHER_FPS} frames/s)"
    )
    fewer = sorted((s for s in means["hybrid"] if s < steps), reverse=True)
    if fewer:
        parts = [f"{_short(means['hybrid'][s] / bot - 1)} from {s:,}" for s in fewer]
        basis += f"; it was {_listed(parts)} steps"
    bc_gaps = {s: mean / bot - 1 for s, mean in means["bc"].items()}
    if all(abs(gap) > BC_TOLERANCE for gap in bc_gaps.values()):
        basis += (
            f", and behaviour cloning stayed more than {_percent(BC_TOLERANCE)} short of the "
            f"bot at every amount measured, up to {max(bc_gaps):,} steps"
        )
    return FramesNeeded("gopher", frames, f"{basis} (docs/results.md, Gopher over seeds)")


STUDENT_DEMO_FRAMES: dict[str, FramesNeeded] = {
    need.game: need for need in (apple_need(), gopher_need()) if need is not None
}


def frames_needed(game: str) -> FramesNeeded | None:
    """The measured need of `game`'s students, or None where no curve was measured."""
    return STUDENT_DEMO_FRAMES.get(game)


def shortfall_warning(game: str, frames: int) -> str | None:
    """The warning for a selection of `frames` frames of `game`, None when it holds enough (or
    the game has no curves)."""
    needed = frames_needed(game)
    if needed is None or frames >= needed.frames:
        return None
    return (
        f"{frames:,} frames is fewer than a student needs ({needed.frames:,}): {needed.basis}. "
        "A student trained on this selection will likely play worse than its demonstrators."
    )
