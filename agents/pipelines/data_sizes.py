"""How many demo frames a distilled student needs, read off the measured data-size curves.

docs/results.md ("Imitation across data sizes") records behaviour cloning's gap to its
demonstrator at several amounts of demo frames (`bench/imitation_data_sizes.py` measures the
whole grid: 2k to 32k frames, several demonstrator styles, BC and a hybrid).
`STUDENT_DEMO_FRAMES` keeps, per game with such measurements, the smallest amount at which BC
came within the pipelines' tolerance (15 %, `BC_TOLERANCE`) of every demonstrator style
measured (people differ more than the styles do, so the least forgiving style sets it); on
Gopher, where BC came within it at no amount measured, the smallest at which the hybrid beat
the demonstrator on the mean over seeds ("Gopher over seeds"). The
console's demo picker warns when a selection for a student holds fewer frames: the student
will likely play worse than the people it copies, so "BC ≈ human" is not to be expected. A
game without such measurements gets no warning, not a guess.
"""

from __future__ import annotations

from dataclasses import dataclass

from games.gopher import AGENT_FRAME_SKIP as GOPHER_FRAME_SKIP


@dataclass(frozen=True)
class FramesNeeded:
    """The demo frames a game's student needs, and the measurement that says so."""

    game: str
    frames: int
    """Recorded frames (the play env's steps) of the selection."""
    basis: str
    """One sentence of what the curves showed, shown beside the warning."""


STUDENT_DEMO_FRAMES: dict[str, FramesNeeded] = {
    "apple": FramesNeeded(
        game="apple",
        frames=32_000,
        basis=(
            "on Apple, behaviour cloning came within 15 % of all three demonstrator styles "
            "measured only from 32,000 frames; at 16,000 it was 12 % short of the game's bot "
            "but 30 % and 38 % short of a quick, imprecise player and a slow, hesitant one "
            "(docs/results.md, Imitation across data sizes)"
        ),
    ),
    "gopher": FramesNeeded(
        game="gopher",
        frames=128_000 * GOPHER_FRAME_SKIP,
        basis=(
            "on Gopher, the hybrid student (α = 0.4) beat the game's bot on the mean over five "
            "seeds only from 128,000 agent steps of demos (512,000 frames, 2.4 h of play at "
            "60 frames/s); from 64,000 steps it tied the bot and from 16,000 it trailed it by a "
            "quarter, and behaviour cloning stayed more than 15 % short of the bot at every "
            "amount measured, up to 256,000 steps (docs/results.md, Gopher over seeds)"
        ),
    ),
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
