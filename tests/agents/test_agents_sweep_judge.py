"""α by the judge: the recommendation on hand-made rows, and a sweep judged end to end."""

from __future__ import annotations

import numpy as np
import pytest

from agents.evaluate import ScoreSummary
from agents.judge import SYNTHETIC
from agents.pipelines.sweep import SweepRow
from agents.pipelines.sweep_judge import AlphaJudgement, judge_sweep, recommend_alpha
from tests.agents.test_agents_judge import bot, random_player


def judged(alpha: float, average: float, rate: float, pairwise: float = 0.5) -> AlphaJudgement:
    return AlphaJudgement(alpha, average, rate, (rate, rate), pairwise, {})


def test_the_most_human_judged_of_the_students_beating_the_demonstrator_is_recommended() -> None:
    rows = [
        judged(0.0, 15.0, 0.9),  # the most human, but below the demonstrator
        judged(0.25, 20.0, 0.4),
        judged(0.5, 25.0, 0.6),
        judged(0.75, 30.0, 0.6, pairwise=0.3),  # same rate, less human pairwise
        judged(1.0, 40.0, 0.1),
    ]
    assert recommend_alpha(rows, 19.0) == rows[2]
    assert recommend_alpha(rows, 35.0) == rows[4]
    assert recommend_alpha(rows, 40.0) is None
    # A tie on both the rate and the pairwise rate goes to the smaller α.
    assert recommend_alpha([judged(0.6, 30, 0.5), judged(0.3, 30, 0.5)], 0).alpha == 0.3  # type: ignore[union-attr]


def sweep_row(alpha: float, average: float) -> SweepRow:
    summary = ScoreSummary(episodes=5, max=average, min=average, average=average, std=0.0)
    return SweepRow(alpha, summary, test_accuracy=0.9, train_seconds=1.0, policy_file="x.pt")


def test_a_sweep_is_judged_beside_its_scores_and_an_alpha_recommended() -> None:
    # Stand-ins for students: α 0.5 plays like the people, α 0.75 and 1 like the optimal player.
    rows = [sweep_row(0.0, 10.0), sweep_row(0.5, 20.0), sweep_row(0.75, 43.0), sweep_row(1.0, 43.0)]
    rollouts = {
        0.0: random_player(5, 200),
        0.5: bot("humanlike", 5, 300),
        0.75: bot("optimal", 5, 100),
        1.0: bot("optimal", 5, 400),
    }
    result = judge_sweep(
        rows,
        rollouts,
        bot("humanlike", 8, 0),
        19.0,
        others={"random": random_player(5, 500)},
        bootstrap=50,
    )
    assert [row.alpha for row in result.rows] == [0.0, 0.5, 0.75, 1.0]
    assert [row.average for row in result.rows] == [10.0, 20.0, 43.0, 43.0]
    assert result.recommended is not None and result.recommended.alpha == 0.5
    by_alpha = {row.alpha: row for row in result.rows}
    assert by_alpha[0.5].judge_rate > 0.6 > 0.2 > by_alpha[1.0].judge_rate
    assert by_alpha[0.5].distances["reaction_s"] < by_alpha[1.0].distances["reaction_s"]
    sources = {"α = 0", "α = 0.5", "α = 0.75", "α = 1", "random"}
    assert set(result.report.judgements) == sources | set(SYNTHETIC)
    row = by_alpha[0.5].csv_row()
    assert row["alpha"] == 0.5 and np.isfinite(row["w_path_efficiency"])
    with pytest.raises(ValueError, match="no rollout"):
        judge_sweep(rows, {0.0: rollouts[0.0]}, bot("humanlike", 8, 0), 19.0)
