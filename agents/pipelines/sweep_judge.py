"""α by the machine judge: beside each sweep student's score, how human the judge finds it and
how far its behaviour is from the human demonstrations, and the α this recommends.

`judge_sweep` takes the sweep's rows (`agents.pipelines.sweep.SweepRow`), a rollout of each
student (`rollout_students`), the human demonstrations and the demonstrator's average score. The
students are the judge's sources (named "α = <α>"), with any `others` (the teacher, bots) beside
them; each student is scored by judges trained on the other sources only
(`agents.judge.judge_sources`). `recommend_alpha` picks, among the students whose average beats
the demonstrator's, the one judged human most often (ties: the higher pairwise rate, then the
smaller α): the most human-like of the students that play better than the people they learned
from, where the paper's `smallest_alpha_beating` takes the smallest such α.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from agents.behaviour import behaviour_distances
from agents.demonstrations import Demonstrations, record_policy
from agents.judge import JudgeReport, judge_sources
from agents.pipelines.sweep import SweepRow, alpha_phase
from agents.policy import Policy


@dataclass(frozen=True)
class AlphaJudgement:
    """One student: its score beside the judge's rate and its behaviour distances."""

    alpha: float
    average: float
    judge_rate: float
    judge_interval: tuple[float, float]
    pairwise: float
    distances: Mapping[str, float]
    """Per behaviour statistic, the Wasserstein distance from the human distribution."""

    def csv_row(self) -> dict[str, Any]:
        return {
            "alpha": self.alpha,
            "average": self.average,
            "judge_rate": self.judge_rate,
            "judge_low": self.judge_interval[0],
            "judge_high": self.judge_interval[1],
            "pairwise": self.pairwise,
            **{f"w_{name}": value for name, value in self.distances.items()},
        }


@dataclass(frozen=True)
class SweepJudgement:
    rows: list[AlphaJudgement]
    """One per sweep row, in the rows' order."""
    recommended: AlphaJudgement | None
    report: JudgeReport


def rollout_students(
    students: Mapping[float, Policy],
    env_id: str,
    num_episodes: int,
    *,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
) -> dict[float, Demonstrations]:
    """`num_episodes` episodes of each student (`SweepResult.students`), seeded alike."""
    return {
        alpha: record_policy(student, env_id, num_episodes, seed=seed, env_kwargs=env_kwargs)
        for alpha, student in students.items()
    }


def recommend_alpha(
    rows: Sequence[AlphaJudgement], demonstrator_average: float
) -> AlphaJudgement | None:
    """The most human-judged student among those whose average beats the demonstrator's."""
    beating = [row for row in rows if row.average > demonstrator_average]
    if not beating:
        return None
    return min(beating, key=lambda row: (-row.judge_rate, -row.pairwise, row.alpha))


def judge_sweep(
    rows: Sequence[SweepRow],
    rollouts: Mapping[float, Demonstrations],
    human: Demonstrations,
    demonstrator_average: float,
    *,
    others: Mapping[str, Demonstrations] | None = None,
    window_s: float | None = None,
    folds: int = 2,
    bootstrap: int = 200,
    seed: int = 0,
) -> SweepJudgement:
    """Judge each student of the sweep and recommend an α (see the module docstring)."""
    missing = [row.alpha for row in rows if row.alpha not in rollouts]
    if missing:
        raise ValueError(f"no rollout of the students of α = {missing}")
    sources = {alpha_phase(row.alpha): rollouts[row.alpha] for row in rows}
    clash = set(sources) & set(others or {})
    if clash:
        raise ValueError(f"source names used twice: {sorted(clash)}")
    sources.update(others or {})
    report = judge_sources(
        human, sources, window_s=window_s, folds=folds, bootstrap=bootstrap, seed=seed
    )
    judged = []
    for row in rows:
        judgement = report.judgements[alpha_phase(row.alpha)]
        distances = behaviour_distances(rollouts[row.alpha], human, bootstrap=0, seed=seed)
        judged.append(
            AlphaJudgement(
                alpha=row.alpha,
                average=row.average,
                judge_rate=judgement.rate,
                judge_interval=judgement.interval,
                pairwise=judgement.pairwise,
                distances={name: d.wasserstein for name, d in distances.items()},
            )
        )
    return SweepJudgement(
        rows=judged, recommended=recommend_alpha(judged, demonstrator_average), report=report
    )
