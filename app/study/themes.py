"""A closed study's comment themes, tied to the behaviour the clips show (docs/study.md,
"Comment themes").

The `comment_themes` job (`app.tasks.themes`) gathers the panel's comments (`study_comments`:
excluded participants and attention items left out, as in the results), groups them
(`agents.themes.theme_comments`), measures the game's behaviour statistics on the window of
each commented clip, and stores `themes_result`: per theme its name, words and counts per source
and answer, and per theme and source the behaviour tie (`ties`): the theme's statistic (a
behaviour theme's own, a cluster's the one that best separates its clips from the other
commented clips), the source's value against the human sources'.

The results page reads the newest such result (`study_themes`) and, when there is none and no
job is under way, submits the job (`themes_panel`); without the optional `themes` extra it says
so instead. `THEME_COLUMNS` and `theme_rows` are themes.csv's. Nothing here loads torch or the
model: they are the job's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from agents.themes import (
    MATCH_THRESHOLD,
    MODEL_NAME,
    NONE_THEME,
    Theme,
    anchors_of,
    best_separating,
    missing_packages,
    separation,
    unavailable_message,
)
from app.jobs.kinds import Registry
from app.jobs.submit import submit_job
from app.models import Clip, EpisodeSource, Job, JobStatus, Study
from app.study.labels import label_rows, participant_rows

KIND = "comment_themes"
HUMAN, MACHINE = "human", "machine"


@dataclass(frozen=True)
class CommentRow:
    """One comment of the panel, on the clip of the source it speaks of."""

    text: str
    source: str
    """The source's label: in a paired study, the machine clip's."""
    source_kind: str
    answer: str
    """`human` or `machine`: what the participant judged that source's clip to be (paired: the
    machine clip picked as the human's, or not)."""
    clip: str
    """The clip's token."""


def study_comments(session: Session, study: Study) -> list[CommentRow]:
    """The comments of the results (excluded participants and attention items left out), each
    with the source and clip it speaks of and the answer given."""
    labels = label_rows(session, study)
    excluded = {row.participant for row in participant_rows(session, study, labels) if row.excluded}
    comments = []
    for row in labels:
        if row.participant in excluded or row.check is not None or not row.comment.strip():
            continue
        clip = row.machine if row.right is not None else row.left
        comments.append(
            CommentRow(
                text=row.comment.strip(),
                source=clip.source.name,
                source_kind=clip.source.source.value,
                answer=HUMAN if row.judged_human else MACHINE,
                clip=clip.token,
            )
        )
    return comments


def judged_sources(study: Study) -> list[Any]:
    return [source for source in study.sources if source.attention_answer is None]


def study_clips(session: Session, study: Study) -> list[Clip]:
    """The study's clips of its judged sources, in the order they were made."""
    judged = {source.id for source in judged_sources(study)}
    clips = session.scalars(select(Clip).where(Clip.study_id == study.id).order_by(Clip.id))
    return [clip for clip in clips if clip.source_id in judged]


def _median(values: Sequence[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if finite else None


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def topic(theme: Mapping[str, Any]) -> str:
    """What a theme's comments speak of, in words: a behaviour's description up to its colon,
    a cluster's central comment."""
    if theme["kind"] == "behaviour":
        return str(theme["description"]).split(":")[0]
    return f"“{theme['name']}”"


def _figure(value: float | None, unit: str) -> str:
    if value is None:
        return "unmeasured"
    text = f"{value:.2g}" if abs(value) < 0.01 and value else f"{round(value, 2):g}"
    return f"{text} {unit}" if unit not in ("share", "ratio", "") else text


def tie_sentence(
    source: str,
    human_source: bool,
    answer: str,
    theme: Mapping[str, Any],
    value: float | None,
    human_value: float | None,
    unit: str,
) -> str:
    """The tie in words, from the figures: "people who called Hybrid a machine wrote about
    reaction time, and its reaction_s is 0 s against the humans' 0.27 s"."""
    called = "a human" if answer == HUMAN else "a machine"
    statistic = theme["statistic"]
    said = f"people who called {source} {called} wrote about {topic(theme)}"
    if human_source:
        return f"{said}; its {statistic} is {_figure(value, unit)} (a human source)"
    return (
        f"{said}, and its {statistic} is {_figure(value, unit)} against the humans' "
        f"{_figure(human_value, unit)}"
    )


def themes_result(
    study: Study,
    comments: Sequence[CommentRow],
    themes: Sequence[Theme],
    clip_sources: Mapping[str, str],
    clip_values: Mapping[str, Mapping[str, Sequence[float]]],
    units: Mapping[str, str],
    *,
    threshold: float = MATCH_THRESHOLD,
) -> dict[str, Any]:
    """The stored result of a study's `comment_themes` job: `themes` in `theme_comments`' order
    (counts per source label and answer, the comments), per judged source and statistic the
    median over its clips' windows (`sources`; `human`: over the human sources' clips pooled),
    and per theme and source with comments in it the tie to behaviour (`ties`). `clip_sources`:
    every judged clip's token → its source's label; `clip_values`: token → statistic → its
    values in the clip's window (none for a clip whose episode could not be read); `units`: the
    game's statistics in its order, with their units."""
    anchors_of(study.game)
    statistics = list(units)
    sources = judged_sources(study)
    clips_of: dict[str, list[str]] = {source.name: [] for source in sources}
    for token, label in clip_sources.items():
        if label in clips_of:
            clips_of[label].append(token)

    def pooled(tokens: Sequence[str], statistic: str) -> float | None:
        return _median(
            [v for token in tokens for v in clip_values.get(token, {}).get(statistic, [])]
        )

    human_tokens = [
        token
        for source in sources
        if source.source == EpisodeSource.HUMAN
        for token in clips_of[source.name]
    ]
    human = {statistic: pooled(human_tokens, statistic) for statistic in statistics}
    source_rows = [
        {
            "label": source.name,
            "kind": source.source.value,
            "human": source.source == EpisodeSource.HUMAN,
            "clips": len(clips_of[source.name]),
            "values": {
                statistic: pooled(clips_of[source.name], statistic) for statistic in statistics
            },
        }
        for source in sources
    ]
    per_comment = {
        statistic: [_mean(list(clip_values.get(c.clip, {}).get(statistic, []))) for c in comments]
        for statistic in statistics
    }
    stored_themes = []
    ties = []
    rows_by_label = {row["label"]: row for row in source_rows}
    for theme in themes:
        counts: dict[str, dict[str, int]] = {}
        for index in theme.members:
            comment = comments[index]
            cell = counts.setdefault(comment.source, {HUMAN: 0, MACHINE: 0})
            cell[comment.answer] += 1
        statistic, separated = theme.statistic, None
        if theme.kind == "cluster":
            found = best_separating(theme.members, per_comment)
            if found is not None:
                statistic, separated = found
        elif statistic is not None:
            others = [i for i in range(len(comments)) if i not in set(theme.members)]
            separated = separation(
                [per_comment[statistic][i] for i in theme.members],
                [per_comment[statistic][i] for i in others],
            )
        stored = {
            "key": theme.key,
            "kind": theme.kind,
            "name": theme.name,
            "words": list(theme.words),
            "description": theme.description,
            "statistic": statistic,
            "unit": units.get(statistic or "", ""),
            "separation": separated,
            "counts": counts,
            "comments": [
                {
                    "text": comments[i].text,
                    "source": comments[i].source,
                    "answer": comments[i].answer,
                    "similarity": similarity,
                }
                for i, similarity in zip(theme.members, theme.similarities, strict=True)
            ],
        }
        stored_themes.append(stored)
        if theme.kind == NONE_THEME or statistic is None:
            continue
        for label, cell in counts.items():
            row = rows_by_label.get(label)
            if row is None:
                continue
            answer = HUMAN if cell[HUMAN] > cell[MACHINE] else MACHINE
            value, human_value = row["values"].get(statistic), human.get(statistic)
            ties.append(
                {
                    "theme": theme.key,
                    "source": label,
                    "answer": answer,
                    "comments": cell[answer],
                    "statistic": statistic,
                    "unit": units.get(statistic, ""),
                    "value": value,
                    "human_value": human_value,
                    "sentence": tie_sentence(
                        label, row["human"], answer, stored, value, human_value,
                        units.get(statistic, ""),
                    ),
                }
            )  # fmt: skip
    return {
        "study": study.name,
        "study_id": study.id,
        "game": study.game,
        "design": study.design,
        "model": MODEL_NAME,
        "threshold": threshold,
        "comments": len(comments),
        "statistics": [{"name": name, "unit": units[name]} for name in statistics],
        "human": human,
        "sources": source_rows,
        "themes": stored_themes,
        "ties": ties,
    }


def study_themes(session: Session, study: Study, *, succeeded: bool = False) -> Job | None:
    """The newest `comment_themes` job of the study (with `succeeded`, the newest that
    succeeded), None when there is none; a succeeded job counts only when its result is of this
    very study, not of an older one of the same slug."""
    query = select(Job).where(Job.kind == KIND).order_by(Job.id.desc())
    if succeeded:
        query = query.where(Job.status == JobStatus.SUCCEEDED)
    for job in session.scalars(query):
        if (job.params or {}).get("study") != study.name:
            continue
        if job.status == JobStatus.SUCCEEDED and (job.result or {}).get("study_id") != study.id:
            continue
        return job
    return None


def themes_panel(
    session: Session, study: Study, kinds: Registry, user_id: int | None
) -> dict[str, Any]:
    """What the closed study's results page shows of its themes: `state` `ready` (with `view`),
    `pending` (the job's id and status; this call submitted it when there was none), `failed`
    (the job's error, its last line) or `unavailable` (the `themes` extra is not installed
    here: nothing is submitted). The caller commits."""
    job = study_themes(session, study)
    if job is None:
        missing = missing_packages()
        if missing:
            return {"state": "unavailable", "message": unavailable_message(missing)}
        job = submit_job(session, kinds, KIND, {"study": study.name}, created_by_id=user_id)
        session.flush()
    if job.status == JobStatus.SUCCEEDED:
        return {"state": "ready", "job": job.id, "view": themes_view(job.result or {})}
    if job.status in (JobStatus.FAILED, JobStatus.CANCELLED):
        lines = [line for line in (job.error or job.status.value).splitlines() if line.strip()]
        return {"state": "failed", "job": job.id, "message": lines[-1] if lines else ""}
    return {"state": "pending", "job": job.id, "status": job.status.value}


def themes_view(result: Mapping[str, Any]) -> dict[str, Any]:
    """A stored result laid out per source: each theme with comments of the source, its counts
    by answer and its tie to behaviour."""
    ties = {(tie["theme"], tie["source"]): tie for tie in result.get("ties") or []}
    sources = []
    for source in result.get("sources") or []:
        label = source["label"]
        rows = []
        for theme in result.get("themes") or []:
            cell = (theme.get("counts") or {}).get(label)
            if not cell:
                continue
            tie = ties.get((theme["key"], label))
            rows.append(
                {
                    "key": theme["key"],
                    "kind": theme["kind"],
                    "name": theme["name"],
                    "words": ", ".join(theme.get("words") or []),
                    "human": cell.get(HUMAN, 0),
                    "machine": cell.get(MACHINE, 0),
                    "statistic": theme.get("statistic") or "",
                    "tie": "" if tie is None else tie["sentence"],
                }
            )
        sources.append({"label": label, "kind": source["kind"], "themes": rows})
    return {
        "comments": result.get("comments", 0),
        "model": result.get("model", ""),
        "threshold": result.get("threshold"),
        "themes": len(result.get("themes") or []),
        "sources": sources,
    }


THEME_COLUMNS = [
    "source_label", "source_kind", "theme", "theme_kind", "theme_name", "words", "statistic",
    "separation", "judged_human", "judged_machine", "source_value", "human_value", "unit", "tie",
]  # fmt: skip
"""themes.csv: a row per judged source and theme with comments of that source."""


def theme_rows(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """themes.csv's rows (`THEME_COLUMNS`) of a stored result: sources in the study's order,
    themes in the result's."""
    ties = {(tie["theme"], tie["source"]): tie for tie in result.get("ties") or []}
    rows = []
    for source in result.get("sources") or []:
        for theme in result.get("themes") or []:
            cell = (theme.get("counts") or {}).get(source["label"])
            if not cell:
                continue
            tie = ties.get((theme["key"], source["label"])) or {}
            rows.append(
                {
                    "source_label": source["label"],
                    "source_kind": source["kind"],
                    "theme": theme["key"],
                    "theme_kind": theme["kind"],
                    "theme_name": theme["name"],
                    "words": " ".join(theme.get("words") or []),
                    "statistic": theme.get("statistic"),
                    "separation": theme.get("separation"),
                    "judged_human": cell.get(HUMAN, 0),
                    "judged_machine": cell.get(MACHINE, 0),
                    "source_value": tie.get("value"),
                    "human_value": tie.get("human_value"),
                    "unit": theme.get("unit"),
                    "tie": tie.get("sentence"),
                }
            )
    return rows
