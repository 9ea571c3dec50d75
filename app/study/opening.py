"""Opening a study (its clips recorded and rendered by jobs) and closing it.

`advance_open(session, study, user_id, kinds, max_clips=...)`: one step of opening a study,
submitting its jobs to the registry `kinds` (`app.tasks.KINDS`, handed down by the caller: the
study sits below the job kinds) at `OPENING_PRIORITY`, below every job submitted by hand (an
admin's training runs first), and refusing a study whose clips (`clips_per_source` × its sources)
are more than `max_clips` (`HUMANLIKE_STUDY_OPEN_MAX_CLIPS`) before it queues any. A bot or policy
source with no recorded episodes gets a `record_demos` job; a human source's demo selection is
frozen; once every source has episodes the clips are rendered by a `render_clips` job; once every
source has its clips the study is open. Each call moves on as far as the finished jobs allow and
says where it stands (`open_progress`); the page polls it, the command line runs the jobs in
process between calls (or follows the worker that claimed one first).

`close_study` closes an open study (audit-logged); `clips_by_source` are the clips opening made.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.demos import DemoError, DemoSelection, select_selected
from app.jobs.kinds import Registry
from app.jobs.submit import submit_job
from app.models import (
    AuditLog,
    Clip,
    EpisodeSource,
    Job,
    JobStatus,
    Study,
    StudySource,
    StudyStatus,
    utcnow,
)
from app.study.errors import StudyError

RENDER_KIND = "render_clips"
RECORD_KIND = "record_demos"
OPENING_PRIORITY = -10
"""The priority of the jobs opening a study queues: below the default 0 of a job submitted by
hand, so that an experimenter's study waits for the trainings admins launched."""

# -- opening ----------------------------------------------------------------------------------


def clips_by_source(session: Session, study: Study) -> dict[int, list[Clip]]:
    clips: dict[int, list[Clip]] = {source.id: [] for source in study.sources}
    rows = session.scalars(select(Clip).where(Clip.study_id == study.id).order_by(Clip.id))
    for clip in rows:
        clips.setdefault(clip.source_id, []).append(clip)
    return clips


def _job_state(job: Job | None) -> dict[str, Any] | None:
    if job is None:
        return None
    return {
        "id": job.id,
        "kind": job.kind,
        "status": job.status.value,
        "fraction": float((job.progress or {}).get("fraction") or 0.0),
        "error": job.error,
    }


def opening_job_ids(study: Study) -> list[int]:
    """The jobs opening `study` queued (recordings, then the rendering), as its config keeps
    them: what its experimenter may follow, though the jobs API is the admins'."""
    jobs = dict((study.config or {}).get("jobs") or {})
    queued = [*dict(jobs.get("record") or {}).values(), jobs.get("render")]
    return [int(job_id) for job_id in queued if job_id is not None]


def opening_job(session: Session, study: Study, job_id: int) -> dict[str, Any]:
    """One job of `study`'s opening as its experimenter sees it (read-only: status, progress,
    error, times); 404 `no_such_job` for a job the opening did not queue, as for no job."""
    job = session.get(Job, job_id) if job_id in opening_job_ids(study) else None
    state = _job_state(job)
    if job is None or state is None:
        raise StudyError(404, "no_such_job", f"study {study.name!r} queued no job {job_id}")
    times = {"created_at": job.created_at, "started_at": job.started_at,
             "finished_at": job.finished_at}  # fmt: skip
    return {
        **state,
        "done": (job.progress or {}).get("done"),
        "total": (job.progress or {}).get("total"),
        **{name: when.isoformat() if when else None for name, when in times.items()},
    }


def open_progress(session: Session, study: Study) -> dict[str, Any]:
    """Where opening a draft stands: the jobs it waits on and how many clips there are."""
    states = []
    for job_id in opening_job_ids(study):
        state = _job_state(session.get(Job, job_id))
        if state is not None:
            states.append(state)
    clip_count = session.scalar(select(func.count()).where(Clip.study_id == study.id)) or 0
    needed = study.clips_per_source * len(study.sources)
    fractions = [state["fraction"] for state in states] or [0.0]
    return {
        "jobs": states,
        "clips": clip_count,
        "clips_needed": needed,
        "fraction": min(1.0, clip_count / needed) if needed else 1.0,
        "jobs_fraction": sum(fractions) / len(fractions),
    }


def _set_job(study: Study, group: str, key: str | None, job_id: int) -> None:
    config = dict(study.config or {})
    jobs = dict(config.get("jobs") or {})
    if key is None:
        jobs[group] = job_id
    else:
        jobs[group] = {**dict(jobs.get(group) or {}), key: job_id}
    config["jobs"] = jobs
    study.config = config


def _failed(job: Job) -> bool:
    return job.status in (JobStatus.FAILED, JobStatus.CANCELLED)


def _freeze_human_episodes(session: Session, study: Study, source: StudySource) -> None:
    selection = DemoSelection.model_validate(source.selection or {"source": ["human"]})
    try:
        episodes = select_selected(session, study.game, selection, ["human"])
    except DemoError as error:
        raise StudyError(409, "no_episodes", f"source {source.name!r}: {error}") from None
    if not episodes:
        raise StudyError(
            409,
            "no_episodes",
            f"source {source.name!r}: no recorded episode of {study.game} matches its selection",
        )
    source.episode_ids = [episode.id for episode in episodes]


def too_many_clips(study: Study, max_clips: int) -> StudyError | None:
    """The refusal (409 `too_many_clips`) of opening `study`, whose clips (`clips_per_source` ×
    its sources) are more than `max_clips`; None when it asks no more."""
    needed = study.clips_per_source * len(study.sources)
    if needed <= max_clips:
        return None
    return StudyError(
        409,
        "too_many_clips",
        f"opening this study would record and render {needed} clips ({study.clips_per_source} "
        f"per source × {len(study.sources)} sources); this service opens studies of at most "
        f"HUMANLIKE_STUDY_OPEN_MAX_CLIPS ({max_clips}): ask for fewer clips per source or "
        "fewer sources",
    )


OPEN_REFUSALS = {
    "open_failed": "Opening stopped: a job it needs failed (its error is beside it in the list).",
    "study_closed": "This study is closed; a closed study cannot be opened again.",
}
"""What the study page says when opening was refused with each code (`too_many_clips` says
its numbers: `open_refusal`)."""


def open_refusal(code: str, study: Study, max_clips: int) -> str:
    """The sentence the experimenter's study page shows for an opening refused with `code` (the
    code itself never reaches the page); empty for none."""
    if not code:
        return ""
    refusal = too_many_clips(study, max_clips) if code == "too_many_clips" else None
    if refusal is not None:
        return refusal.message[0].upper() + refusal.message[1:] + "."
    return OPEN_REFUSALS.get(code, "Opening stopped; try again, or ask an admin.")


def advance_open(
    session: Session, study: Study, user_id: int | None, kinds: Registry, *, max_clips: int
) -> dict[str, Any]:
    """Move the opening of `study` on as far as it can go now (the caller commits).

    Returns `{"status": ..., "progress": open_progress(...)}`. Refuses with `StudyError` 409
    `study_closed` for a closed study, `open_failed` when a job it needs failed, and
    `too_many_clips` for a study of more than `max_clips` clips, before it queues a job."""
    if study.status == StudyStatus.OPEN:
        return {"status": "open", "progress": open_progress(session, study)}
    if study.status == StudyStatus.CLOSED:
        raise StudyError(409, "study_closed", f"study {study.name!r} is closed")
    clips = clips_by_source(session, study)
    if all(len(clips[source.id]) >= study.clips_per_source for source in study.sources):
        study.status = StudyStatus.OPEN
        study.opened_at = utcnow()
        session.add(AuditLog(user_id=user_id, action="study.open", target=study.name, detail={}))
        session.flush()
        return {"status": "open", "progress": open_progress(session, study)}
    refusal = too_many_clips(study, max_clips)
    if refusal is not None:
        raise refusal
    jobs = dict((study.config or {}).get("jobs") or {})
    render_id = jobs.get("render")
    if render_id is not None:
        render = session.get(Job, render_id)
        if render is not None and not _failed(render) and render.status != JobStatus.SUCCEEDED:
            return {"status": "rendering", "progress": open_progress(session, study)}
        if render is not None and _failed(render):
            raise StudyError(
                409, "open_failed", f"rendering the clips failed (job {render.id}): {render.error}"
            )
        if render is not None and render.status == JobStatus.SUCCEEDED:
            raise StudyError(
                409,
                "open_failed",
                f"the render job {render.id} made too few clips (fewer than "
                f"{study.clips_per_source} of some source)",
            )
    waiting = False
    recorded = dict(jobs.get("record") or {})
    for index, source in enumerate(study.sources):
        if source.episode_ids:
            continue
        if source.source == EpisodeSource.HUMAN or source.selection:
            _freeze_human_episodes(session, study, source)
            continue
        job_id = recorded.get(str(source.id))
        if job_id is None:
            params: dict[str, Any] = {
                "game": study.game,
                "episodes": study.clips_per_source,
                "seed": (study.seed * 1000 + index * 100) % 2**31,
            }
            if source.source == EpisodeSource.BOT:
                params["bot"] = source.bot_name
            else:
                params["policy"] = source.policy_id
            job = submit_job(
                session,
                kinds,
                RECORD_KIND,
                params,
                created_by_id=user_id,
                priority=OPENING_PRIORITY,
            )
            _set_job(study, "record", str(source.id), job.id)
            waiting = True
            continue
        job = session.get_one(Job, job_id)
        if _failed(job):
            raise StudyError(
                409,
                "open_failed",
                f"recording source {source.name!r} failed (job {job.id}): {job.error}",
            )
        if job.status != JobStatus.SUCCEEDED:
            waiting = True
            continue
        source.episode_ids = list((job.result or {}).get("episode_ids") or [])
    if waiting:
        session.flush()
        return {"status": "recording", "progress": open_progress(session, study)}
    job = submit_job(
        session,
        kinds,
        RENDER_KIND,
        {"study": study.id},
        created_by_id=user_id,
        priority=OPENING_PRIORITY,
    )
    _set_job(study, "render", None, job.id)
    session.flush()
    return {"status": "rendering", "progress": open_progress(session, study)}


def close_study(session: Session, study: Study, user_id: int | None) -> None:
    if study.status == StudyStatus.CLOSED:
        return
    if study.status != StudyStatus.OPEN:
        raise StudyError(409, "study_not_open", f"study {study.name!r} is not open")
    study.status = StudyStatus.CLOSED
    study.closed_at = utcnow()
    session.add(AuditLog(user_id=user_id, action="study.close", target=study.name, detail={}))
    session.flush()
