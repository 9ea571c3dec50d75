"""A study's answers joined to what they were about, and the results computed from them.

- `label_rows(session, study)`: one `LabelRow` per stored answer (the clip, its source, policy
  and episode; in a paired study the right clip's too), in participant and position order.
- `participant_rows(session, study, labels)`: per participant: answers, hit rate, false-alarm
  rate, d′ and c (2AFC in a paired study), and whether the attention checks exclude them.
- `study_results(session, study)`: everything the results page and summary.csv show (see
  `app.study.statistics` for the formulas), with the machine judge's rates and their Spearman
  correlation with the panel's when a `judge` job judged the study (`app.study.judging`).
  Excluded participants' answers and attention-check items are left out of every figure but
  the exclusion list. A paired study's results hold its sources' Bradley–Terry ranking
  (`paired_ranking`, `app.study.ranking`), bootstrapped over participants from the study's seed.

A single study's "hit" is answering `human` for a human clip, a "false alarm" answering `human`
for a machine clip. A paired study's answer is which side the human played: its hit is `left`
when the human was left, its false alarm `left` when the human was right.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import (
    Assignment,
    Clip,
    Episode,
    EpisodeSource,
    Label,
    Participant,
    Study,
    StudySource,
)
from app.study import statistics as st
from app.study.assignments import shown_answer
from app.study.judging import judge_beside_panel, study_judge
from app.study.ranking import Comparison, RankedSource, rank_sources


@dataclass(frozen=True)
class ClipInfo:
    token: str
    source: StudySource
    episode_id: str | None


@dataclass
class LabelRow:
    participant: int
    assignment: str
    position: int
    item: str
    left: ClipInfo
    right: ClipInfo | None
    answer: str
    comment: str
    response_ms: int | None
    watched_ms: int | None
    answered_at: datetime
    check: str | None
    """The known answer of an attention-check item; None for a judged item."""

    @property
    def human_side(self) -> str | None:
        """Paired: the side the human played (`left`/`right`), None if neither did."""
        if self.right is None:
            return None
        if self.left.source.source == EpisodeSource.HUMAN:
            return "left"
        if self.right.source.source == EpisodeSource.HUMAN:
            return "right"
        return None

    @property
    def machine(self) -> ClipInfo:
        """Paired: the clip of the item that a human did not play."""
        if self.right is not None and self.human_side == "left":
            return self.right
        return self.left

    @property
    def judged_human(self) -> bool:
        """Single: the clip was called human. Paired: the machine clip was picked as human."""
        if self.right is None:
            return self.answer == "human"
        return self.answer != self.human_side

    @property
    def passed_check(self) -> bool | None:
        return None if self.check is None else self.answer == self.check


def _clips(session: Session, study: Study) -> dict[int, ClipInfo]:
    sources = {source.id: source for source in study.sources}
    return {
        clip.id: ClipInfo(clip.token, sources[clip.source_id], clip.episode_id)
        for clip in session.scalars(select(Clip).where(Clip.study_id == study.id))
    }


def label_rows(session: Session, study: Study) -> list[LabelRow]:
    clips = _clips(session, study)
    assignments = {
        assignment.id: assignment
        for assignment in session.scalars(select(Assignment).where(Assignment.study_id == study.id))
    }
    labels = session.scalars(
        select(Label)
        .join(Assignment, Label.assignment_id == Assignment.id)
        .where(Assignment.study_id == study.id)
        .order_by(Assignment.participant_id, Label.position)
    )
    rows = []
    for label in labels:
        assignment = assignments[label.assignment_id]
        entry = assignment.order[label.position] if label.position < len(assignment.order) else {}
        rows.append(
            LabelRow(
                participant=assignment.participant_id,
                assignment=assignment.token,
                position=label.position,
                item=label.item,
                left=clips[label.clip_id],
                right=clips[label.clip_right_id] if label.clip_right_id else None,
                answer=shown_answer(study, label.answer),
                comment=label.comment or "",
                response_ms=label.response_ms,
                watched_ms=label.watched_ms,
                answered_at=label.created_at,
                check=entry.get("check"),
            )
        )
    return rows


@dataclass
class ParticipantRow:
    participant: int
    prolific_pid: str | None
    prolific_study_id: str | None
    prolific_session_id: str | None
    started_at: datetime
    completed_at: datetime | None
    answers: int
    hit_rate: float
    false_alarm_rate: float
    d_prime: float
    criterion: float
    excluded: bool
    exclusion_reason: str
    checks_passed: int = 0
    checks: int = 0


def participant_rows(
    session: Session, study: Study, labels: list[LabelRow]
) -> list[ParticipantRow]:
    by_participant: dict[int, list[LabelRow]] = defaultdict(list)
    for row in labels:
        by_participant[row.participant].append(row)
    rows = []
    assignments = session.execute(
        select(Assignment, Participant)
        .join(Participant, Assignment.participant_id == Participant.id)
        .where(Assignment.study_id == study.id)
        .order_by(Assignment.id)
    )
    for assignment, participant in assignments:
        mine = by_participant.get(participant.id, [])
        judged = [row for row in mine if row.check is None]
        checks = [row for row in mine if row.check is not None]
        failed = sum(1 for row in checks if not row.passed_check)
        if study.design == "paired":
            lefts = [row for row in judged if row.human_side == "left"]
            rights = [row for row in judged if row.human_side == "right"]
            hits = sum(1 for row in lefts if row.answer == "left")
            alarms = sum(1 for row in rights if row.answer == "left")
            hit_rate = hits / len(lefts) if lefts else math.nan
            fa_rate = alarms / len(rights) if rights else math.nan
            d, c = st.dprime_2afc(hits, len(lefts), alarms, len(rights))
        else:
            humans = [row for row in judged if row.left.source.source == EpisodeSource.HUMAN]
            machines = [row for row in judged if row.left.source.source != EpisodeSource.HUMAN]
            hits = sum(1 for row in humans if row.answer == "human")
            alarms = sum(1 for row in machines if row.answer == "human")
            hit_rate = hits / len(humans) if humans else math.nan
            fa_rate = alarms / len(machines) if machines else math.nan
            d, c = st.dprime_yes_no(hits, len(humans), alarms, len(machines))
        reason = f"failed {failed} of {len(checks)} attention checks" if failed else ""
        rows.append(
            ParticipantRow(
                participant=participant.id,
                prolific_pid=participant.prolific_pid,
                prolific_study_id=participant.prolific_study_id,
                prolific_session_id=participant.prolific_session_id,
                started_at=assignment.created_at,
                completed_at=assignment.completed_at,
                answers=len(mine),
                hit_rate=hit_rate,
                false_alarm_rate=fa_rate,
                d_prime=d,
                criterion=c,
                excluded=failed > 0,
                exclusion_reason=reason,
                checks_passed=len(checks) - failed,
                checks=len(checks),
            )
        )
    return rows


@dataclass
class SourceResult:
    source: StudySource
    n: int
    judged_human: int
    rate: float
    wilson_low: float
    wilson_high: float
    p_vs_half: float
    p_vs_human: float
    humanness_ratio: float
    median_response_ms: float
    score: dict[str, float]
    comments: list[str] = field(default_factory=list)
    participants_needed: int | None = None
    """Participants to tell this source's rate from the human rate at 80 % power (single), or
    from chance (paired)."""
    judge_rate: float = math.nan
    """The machine judge's rate of this source, when a `judge` job judged the study's sources
    (`app.study.judging`); its interval below (none for a human source)."""
    judge_low: float = math.nan
    judge_high: float = math.nan


def _scores(session: Session, study: Study) -> dict[int, list[float]]:
    rows = session.execute(
        select(Clip.source_id, Episode.id, Episode.score)
        .join(Episode, Clip.episode_id == Episode.id)
        .where(Clip.study_id == study.id)
    )
    seen: set[tuple[int, str]] = set()
    scores: dict[int, list[float]] = defaultdict(list)
    for source_id, episode_id, score in rows:
        if score is not None and (source_id, episode_id) not in seen:
            seen.add((source_id, episode_id))
            scores[source_id].append(float(score))
    return scores


def study_results(session: Session, study: Study) -> dict[str, Any]:
    labels = label_rows(session, study)
    participants = participant_rows(session, study, labels)
    excluded = {row.participant for row in participants if row.excluded}
    kept = [row for row in labels if row.participant not in excluded and row.check is None]
    paired = study.design == "paired"
    per_source: dict[int, list[LabelRow]] = defaultdict(list)
    for row in kept:
        if paired:
            per_source[row.machine.source.id].append(row)
            if row.human_side is not None:
                human = row.left if row.human_side == "left" else row.right
                assert human is not None
                per_source[human.source.id].append(row)
        else:
            per_source[row.left.source.id].append(row)
    human_ids = {s.id for s in study.sources if s.source == EpisodeSource.HUMAN}
    human_rows = [row for source_id in human_ids for row in per_source.get(source_id, [])]

    def judged_human(source: StudySource, row: LabelRow) -> bool:
        if not paired:
            return row.answer == "human"
        if source.id in human_ids:
            return row.answer == row.human_side
        return row.judged_human

    human_k = sum(
        1
        for source_id in human_ids
        for row in per_source.get(source_id, [])
        if judged_human(next(s for s in study.sources if s.id == source_id), row)
    )
    human_rate = human_k / len(human_rows) if human_rows and not paired else math.nan
    per_participant = int((study.config or {}).get("items_per_source") or study.clips_per_source)
    scores = _scores(session, study)
    results = []
    for source in study.sources:
        if source.attention_answer is not None:
            continue
        rows = per_source.get(source.id, [])
        n = len(rows)
        k = sum(1 for row in rows if judged_human(source, row))
        rate = k / n if n else math.nan
        low, high = st.wilson(k, n)
        is_human = source.id in human_ids
        if paired:
            needed = st.participants_for_power(rate, 0.5, per_participant, one_sample=True)
        elif is_human:
            needed = None
        else:
            needed = st.participants_for_power(rate, human_rate, per_participant)
        results.append(
            SourceResult(
                source=source,
                n=n,
                judged_human=k,
                rate=rate,
                wilson_low=low,
                wilson_high=high,
                p_vs_half=st.binomial_p(k, n, 0.5),
                p_vs_human=math.nan if is_human or paired else st.binomial_p(k, n, human_rate),
                humanness_ratio=rate / human_rate if human_rate and not paired else math.nan,
                median_response_ms=st.median(
                    [float(row.response_ms) for row in rows if row.response_ms is not None]
                ),
                score=st.score_summary(scores.get(source.id, [])),
                comments=[row.comment for row in rows if row.comment.strip()],
                participants_needed=needed,
            )
        )
    judge = None
    judge_job = study_judge(session, study)
    if judge_job is not None:
        panel = {result.source.name: result.rate for result in results}
        judge = judge_beside_panel(judge_job, study, panel)
        for result in results:
            judged = judge["rates"].get(result.source.name)
            if judged is not None:
                result.judge_rate = judged["rate"]
                result.judge_low, result.judge_high = judged["low"], judged["high"]
    return {
        "sources": results,
        "judge": judge,
        "participants": participants,
        "excluded": [row for row in participants if row.excluded],
        "fleiss_kappa": _kappa(kept, paired),
        "human_rate": human_rate,
        "labels": labels,
        "answers": len(kept),
        "ranking": paired_ranking(study, kept) if paired else [],
    }


def paired_ranking(study: Study, kept: list[LabelRow]) -> list[RankedSource]:
    """The judged sources of a paired study ranked by how often their clip was picked as the
    human's (Bradley–Terry, `app.study.ranking`), from the answers `study_results` counts."""
    comparisons = []
    for row in kept:
        if row.human_side is None or row.right is None:
            continue
        human = row.left if row.human_side == "left" else row.right
        machine, people = row.machine.source.id, human.source.id
        winner, loser = (machine, people) if row.judged_human else (people, machine)
        comparisons.append(Comparison(row.participant, winner, loser))
    judged = [source for source in study.sources if source.attention_answer is None]
    humans = [source.id for source in judged if source.source == EpisodeSource.HUMAN]
    return rank_sources(comparisons, [source.id for source in judged], humans, seed=study.seed)


def _kappa(rows: list[LabelRow], paired: bool) -> float:
    table: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for row in rows:
        key = row.machine.token if paired else row.left.token
        table[key][0 if row.judged_human else 1] += 1
    return st.fleiss_kappa(list(table.values()))
