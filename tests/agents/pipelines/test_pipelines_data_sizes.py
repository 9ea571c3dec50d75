"""The demo frames a student needs (agents.pipelines.data_sizes) and the data-size curves' grid,
which decides what each point of the curves was trained on (agents.pipelines.data_size_curves)."""

from __future__ import annotations

import copy
import csv
from pathlib import Path

import pytest

from agents.pipelines.data_size_curves import (
    append_row,
    epochs_for,
    first_frames,
    measured,
    record_style,
    run,
)
from agents.pipelines.data_sizes import (
    STUDENT_DEMO_FRAMES,
    apple_need,
    frames_needed,
    gopher_need,
    shortfall_warning,
)
from agents.pipelines.measured import APPLE_DATA_SIZES, csv_rows, over_seeds
from games import GAMES


@pytest.mark.parametrize("game", sorted(STUDENT_DEMO_FRAMES))
def test_a_selection_short_of_the_measured_need_is_warned_about_and_one_at_it_is_not(
    game: str,
) -> None:
    needed = STUDENT_DEMO_FRAMES[game].frames
    warning = shortfall_warning(game, needed - 1)
    assert warning is not None and f"{needed - 1:,} frames is fewer" in warning
    assert f"({needed:,})" in warning and STUDENT_DEMO_FRAMES[game].basis in warning
    assert shortfall_warning(game, needed) is None
    assert shortfall_warning(game, needed * 4) is None


def test_gophers_need_is_counted_in_the_frames_people_record() -> None:
    # The curves count agent steps of 4 frames; a selection counts the play env's frames.
    assert STUDENT_DEMO_FRAMES["gopher"].frames == 128_000 * 4
    assert shortfall_warning("gopher", 128_000) is not None


def test_games_without_curves_get_no_guess() -> None:
    for game in set(GAMES) - set(STUDENT_DEMO_FRAMES):
        assert frames_needed(game) is None
        assert shortfall_warning(game, 0) is None


def test_no_student_of_the_curves_makes_more_updates_than_the_full_epochs() -> None:
    assert epochs_for(2_000, 8_000) == 100 and epochs_for(8_000, 8_000) == 100
    assert epochs_for(16_000, 8_000) == 50 and epochs_for(32_000, 8_000) == 25
    assert (
        epochs_for(24_000, 8_000) * 24_000 >= 100 * 8_000 > (epochs_for(24_000, 8_000) - 1) * 24_000
    )


def test_a_smaller_size_is_a_prefix_of_the_larger() -> None:
    demos = record_style("hesitant", 2_000)
    for frames in (1, 900, 1_000, 2_000):
        subset = first_frames(demos, frames)
        assert subset.num_steps == frames
        flat, whole = subset.transitions(), demos.transitions()
        assert (flat.actions == whole.actions[:frames]).all()
        assert (flat.observations == whole.observations[:frames]).all()


def test_a_rerun_measures_only_the_rows_its_csv_lacks(tmp_path: Path) -> None:
    """A stopped grid goes on where it stopped: rows already in the CSV are not trained again."""
    csv_path = tmp_path / "sizes.csv"

    def grid() -> None:
        run(
            ["hesitant"],
            [0.0],
            [200, 400],
            teacher=None,
            episodes=2,
            demonstrator_episodes=2,
            full_epochs_frames=10,  # 5 epochs at 200 frames: seconds, not a minute
            csv_path=csv_path,
        )

    assert measured(csv_path) == set()
    row = {"style": "hesitant", "alpha": 0.0, "frames": 400}
    append_row(csv_path, row)
    assert measured(csv_path) == {("hesitant", 0.0, 400)}
    grid()
    lines = csv_path.read_text().splitlines()
    assert len(lines) == 3  # the header, the row that was there, the one it lacked
    assert measured(csv_path) == {("hesitant", 0.0, 400), ("hesitant", 0.0, 200)}
    grid()
    assert csv_path.read_text().splitlines() == lines


def test_the_needs_and_their_reasons_are_read_from_the_measured_results(tmp_path: Path) -> None:
    # Apple: the curves' CSV; BC made within the tolerance at 16,000 frames moves the need there.
    rows = csv_rows(APPLE_DATA_SIZES)
    for row in rows:
        if row["alpha"] == "0.0" and row["frames"] == "16000":
            row["gap"] = "-0.1"
    curves = tmp_path / "curves.csv"
    with curves.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    moved = apple_need(curves)
    assert moved is not None and moved.frames == 16_000
    assert (
        "only from 16,000 frames; at 8,000 it was 25 % short of a quick, imprecise player, "
        "42 % short of the game's bot and 69 % short" in moved.basis
    )
    assert apple_need() == STUDENT_DEMO_FRAMES["apple"]
    # Gopher: over-seeds.json; a hybrid from 64,000 steps above the bot's mean moves it there.
    gopher = copy.deepcopy(over_seeds()["gopher"])
    for row in gopher["more_demos"]:
        if (row["student"], row["demo_steps"]) == ("hybrid", 64_000):
            row["averages"] = [1_000.0] * len(row["averages"])
    earlier = gopher_need(gopher)
    assert earlier is not None and earlier.frames == 64_000 * 4
    assert "from 64,000 agent steps of demos (256,000 frames" in earlier.basis
    assert "it was 25 % short from 16,000 steps" in earlier.basis
    assert gopher_need() == STUDENT_DEMO_FRAMES["gopher"]
