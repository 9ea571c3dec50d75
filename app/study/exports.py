"""A closed study's CSV files: labels, summary, participants (the columns are the protocol's),
behaviour (an extension: the machine judge's behaviour statistics per source) and themes (an
extension: the comment themes per source, `app.study.themes`).

`export_csv(session, study, name, user_id)` writes the audit-log entry and returns the text;
a study that is not closed is refused (`StudyError` 409 `study_open`; a draft has nothing to
export either, and gets the same refusal). Empty cells are NaN figures and missing values; a
text cell a spreadsheet would run as a formula (a comment `=...`) is written behind a single
quote (`agents.csv_cells`).
"""

from __future__ import annotations

import csv
import io
import math
from typing import Any

from sqlalchemy.orm import Session

from agents.csv_cells import safe_cell
from app.models import Study, StudyStatus, User
from app.study.judging import BEHAVIOUR_COLUMNS
from app.study.labels import study_results
from app.study.leaderboard import closed_studies, leaderboard, leaderboard_rows
from app.study.planning import preregistration
from app.study.studies import StudyError, audit
from app.study.themes import THEME_COLUMNS, study_themes, theme_rows

LABEL_COLUMNS = [
    "study", "participant", "assignment", "position", "item", "clip", "source_label",
    "source_kind", "policy_id", "episode_id", "answer", "comment", "response_ms", "watched_ms",
    "answered_at",
]  # fmt: skip
PAIRED_COLUMNS = [
    "clip_right", "source_label_right", "source_kind_right", "policy_id_right", "episode_id_right",
]  # fmt: skip
SUMMARY_COLUMNS = [
    "source_label", "source_kind", "n", "judged_human", "rate", "wilson_low", "wilson_high",
    "p_vs_half", "p_vs_human", "humanness_ratio", "median_response_ms", "score_avg", "score_std",
    "score_min", "score_max", "judge_rate", "judge_low", "judge_high",
]  # fmt: skip
"""The protocol's columns, then (an extension, appended) the machine judge's rate and interval
(empty unless a `judge` job judged the study's sources)."""
PARTICIPANT_COLUMNS = [
    "participant", "prolific_pid", "started_at", "completed_at", "answers", "hit_rate",
    "false_alarm_rate", "d_prime", "criterion", "excluded", "exclusion_reason",
    "prolific_study_id", "prolific_session_id",
]  # fmt: skip
"""The protocol's columns, then (an extension, appended) Prolific's STUDY_ID and SESSION_ID
the participant came with."""
BEHAVIOUR_SOURCE_COLUMNS = ["source_label", "source_kind"]
"""behaviour.csv's first columns; `app.study.judging.BEHAVIOUR_COLUMNS` follow (an extension: a
row per judged source and behaviour statistic of the study's `judge` job; only the header when
no judge job judged the study)."""
EXPORTS = ("labels", "summary", "participants", "behaviour", "themes", "ranking", "plan")
RANKING_COLUMNS = [
    "rank", "source_label", "source_kind", "wins", "comparisons", "strength", "strength_low",
    "strength_high", "p_vs_human", "p_low", "p_high", "rank_low", "rank_high",
]  # fmt: skip
"""ranking.csv (an extension): a paired study's Bradley–Terry ranking (`app.study.ranking`), a
row per judged source, the most human-looking first; only the header for a single study."""
PLAN_COLUMNS = ["section", "name", "value"]
"""plan.csv (an extension): the preregistration-style summary (`app.study.planning`), a row per
fact: study, design, source, exclusions, size, plan, test, record."""
LEADERBOARD_COLUMNS = [
    "rank", "agent", "agent_kind", "policy_id", "bot", "estimate", "design", "source_label",
    "studies", "n", "judged_human", "humanness_ratio", "ratio_low", "ratio_high", "tau2",
]  # fmt: skip
"""leaderboard-GAME.csv (an extension, `app.study.leaderboard`): per agent its pooled row
(`estimate` "pooled", or "single study"), then a row per study (`estimate` the study's slug)."""


def _cell(value: Any) -> Any:
    """A value as its CSV cell: figures formatted, text made safe to open in a spreadsheet
    (`agents.csv_cells.safe_cell`)."""
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    if isinstance(value, bool):
        return "true" if value else "false"
    if hasattr(value, "isoformat"):
        return value.isoformat()
    return safe_cell(value)


def _write(columns: list[str], rows: list[dict[str, Any]]) -> str:
    """The CSV text of `rows` (RFC 4180: lines end in CRLF, so a cell holding a CR or a newline
    is quoted, and a comment's CR cannot end its row)."""
    buffer = io.StringIO(newline="")
    writer = csv.writer(buffer, lineterminator="\r\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(column)) for column in columns])
    return buffer.getvalue()


def labels_csv(study: Study, results: dict[str, Any]) -> str:
    paired = study.design == "paired"
    rows = []
    for row in results["labels"]:
        line = {
            "study": study.name,
            "participant": row.participant,
            "assignment": row.assignment,
            "position": row.position,
            "item": row.item,
            "clip": row.left.token,
            "source_label": row.left.source.name,
            "source_kind": row.left.source.source.value,
            "policy_id": row.left.source.policy_id,
            "episode_id": row.left.episode_id,
            "answer": row.answer,
            "comment": row.comment,
            "response_ms": row.response_ms,
            "watched_ms": row.watched_ms,
            "answered_at": row.answered_at,
        }
        if paired and row.right is not None:
            line |= {
                "clip_right": row.right.token,
                "source_label_right": row.right.source.name,
                "source_kind_right": row.right.source.source.value,
                "policy_id_right": row.right.source.policy_id,
                "episode_id_right": row.right.episode_id,
            }
        rows.append(line)
    return _write(LABEL_COLUMNS + (PAIRED_COLUMNS if paired else []), rows)


def summary_csv(results: dict[str, Any]) -> str:
    rows = [
        {
            "source_label": result.source.name,
            "source_kind": result.source.source.value,
            "n": result.n,
            "judged_human": result.judged_human,
            "rate": result.rate,
            "wilson_low": result.wilson_low,
            "wilson_high": result.wilson_high,
            "p_vs_half": result.p_vs_half,
            "p_vs_human": result.p_vs_human,
            "humanness_ratio": result.humanness_ratio,
            "median_response_ms": result.median_response_ms,
            "score_avg": result.score["average"],
            "score_std": result.score["std"],
            "score_min": result.score["min"],
            "score_max": result.score["max"],
            "judge_rate": result.judge_rate,
            "judge_low": result.judge_low,
            "judge_high": result.judge_high,
        }
        for result in results["sources"]
    ]
    return _write(SUMMARY_COLUMNS, rows)


def behaviour_csv(results: dict[str, Any]) -> str:
    judge = results.get("judge") or {"statistics": [], "behaviour": {}}
    rows = [
        {
            "source_label": result.source.name,
            "source_kind": result.source.source.value,
            **judge["behaviour"][result.source.name][statistic],
        }
        for statistic in judge["statistics"]
        for result in results["sources"]
        if statistic in (judge["behaviour"].get(result.source.name) or {})
    ]
    return _write(BEHAVIOUR_SOURCE_COLUMNS + list(BEHAVIOUR_COLUMNS), rows)


def themes_csv(session: Session, study: Study) -> str:
    """themes.csv (an extension, `app.study.themes.THEME_COLUMNS`): the study's newest succeeded
    `comment_themes` result, a row per source and theme; only the header without one (an
    export never submits the job: the results page does)."""
    job = study_themes(session, study, succeeded=True)
    return _write(THEME_COLUMNS, theme_rows(job.result or {}) if job is not None else [])


def participants_csv(results: dict[str, Any]) -> str:
    rows = [
        {column: getattr(row, column) for column in PARTICIPANT_COLUMNS}
        for row in results["participants"]
    ]
    return _write(PARTICIPANT_COLUMNS, rows)


def require_closed(study: Study) -> None:
    if study.status != StudyStatus.CLOSED:
        raise StudyError(
            409, "study_open", f"study {study.name!r} is {study.status.value}; close it first"
        )


def export_csv(session: Session, study: Study, name: str, user_id: int | None) -> str:
    """The CSV `name` (labels, summary, participants) of a closed study (the caller commits)."""
    if name not in EXPORTS:
        raise StudyError(404, "not_found", f"no export {name[:32]!r}; one of {list(EXPORTS)}")
    require_closed(study)
    results = study_results(session, study)
    if name == "labels":
        text = labels_csv(study, results)
    elif name == "summary":
        text = summary_csv(results)
    elif name == "behaviour":
        text = behaviour_csv(results)
    elif name == "themes":
        text = themes_csv(session, study)
    elif name == "ranking":
        text = ranking_csv(results)
    elif name == "plan":
        text = plan_csv(study)
    else:
        text = participants_csv(results)
    audit(session, user_id, "export", study, file=f"{name}.csv", rows=text.count("\n") - 1)
    return text


def ranking_csv(results: dict[str, Any]) -> str:
    labels = {result.source.id: result.source for result in results["sources"]}
    rows = [
        {
            "source_label": labels[row.source].name,
            "source_kind": labels[row.source].source.value,
            **{column: getattr(row, column) for column in RANKING_COLUMNS[3:]},
            "rank": row.rank,
        }
        for row in results.get("ranking") or []
    ]
    return _write(RANKING_COLUMNS, rows)


def plan_rows(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """`app.study.planning.preregistration` as plan.csv's rows."""
    rows: list[dict[str, Any]] = [
        {"section": "study", "name": name, "value": summary[name]}
        for name in ("study", "title", "game")
    ]
    rows += [
        {"section": "design", "name": name, "value": summary[name]}
        for name in ("design", "question", "clip_seconds", "clips_per_source", "items_per_source")
    ]
    for source in summary["sources"]:
        what = [source["kind"]]
        what += [f"policy {source['policy']}"] if source["policy"] is not None else []
        what += [f"bot {source['bot']}"] if source["bot"] else []
        what += [f"attention check, answer {source['attention']}"] if source["attention"] else []
        rows.append({"section": "source", "name": source["label"], "value": "; ".join(what)})
    rows.append({"section": "exclusions", "name": "rule", "value": summary["exclusions"]})
    rows.append(
        {"section": "size", "name": "target_participants", "value": summary["target_participants"]}
    )
    for name, value in (summary["plan"] or {}).items():
        if isinstance(value, dict):
            rows += [{"section": "plan", "name": f"{name}_{key}", "value": inner}
                     for key, inner in value.items()]  # fmt: skip
        elif isinstance(value, list):
            rows.append({"section": "plan", "name": name, "value": " ".join(map(str, value))})
        else:
            rows.append({"section": "plan", "name": name, "value": value})
    rows += [{"section": "test", "name": str(number), "value": test}
             for number, test in enumerate(summary["tests"], start=1)]  # fmt: skip
    rows += [{"section": "record", "name": name, "value": summary[name]}
             for name in ("created_at", "opened_at")]  # fmt: skip
    return rows


def plan_csv(study: Study) -> str:
    return _write(PLAN_COLUMNS, plan_rows(preregistration(study)))


def export_leaderboard(session: Session, game: str, user: User | None) -> str:
    """leaderboard-GAME.csv over the closed studies of `game` that `user` may see (the caller
    commits): an export of each of them, audit-logged on each."""
    studies = closed_studies(session, game, user)
    text = _write(LEADERBOARD_COLUMNS, leaderboard_rows(leaderboard(session, studies)))
    for study in studies:
        audit(session, user.id if user else None, "export", study,
              file=f"leaderboard-{game}.csv", rows=text.count("\n") - 1)  # fmt: skip
    return text
