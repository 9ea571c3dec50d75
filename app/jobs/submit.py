"""The calls the three faces of the job system share (the JSON API, the command line, the admin
console): submit a job, run one in this process, cancel one, describe one.

- `submit_job(session, kinds, kind, params, created_by_id=None, parent_id=None, priority=0)` finds
  `kind` in
  the registry `kinds` (`app.tasks.KINDS`), checks `params` against its pydantic model (a
  `JobParamsError` naming the field when they do not fit), resolves the demo selection
  (`demos.*`, `app.demos.resolve_demos`) into the episode ids it matches *now* and freezes them
  into `jobs.demo_episode_ids` (a selection matching nothing is a `JobParamsError` naming
  `demos`), runs the kind's own checks (a policy id that exists, of the right game), and queues
  the job. The caller commits. `params` may be nested (`{"demos": {"source": "human"}}`) or
  use dotted keys (`{"demos.source": "human"}`), as the command line and HTML forms send them.
- `run_job_in_process(settings, kinds, job_id, on_progress=None)` runs that job to its end and
  returns the finished `Job` row: here, exactly as a worker would (`app.jobs.worker.Worker.execute`:
  heartbeat, progress, log, outcome), when this process claims it; else, when a worker claimed it
  first (a `humanlike run` next to the command), it follows that worker's run, handing the
  stored progress to `on_progress`, and never runs the job a second time.
- `cancel_job(session, job)`: a queued job is cancelled at once, a running one is asked to stop
  (its worker notices at the next heartbeat).
- `job_dict(job)`: the JSON a job is described by (`GET /api/jobs/{id}`, `jobs show --json`).
- `parse_param(text)` / `nest_params(pairs)`: `key=value` strings (dotted keys, JSON values when
  they parse, else strings) into the nested mapping `submit_job` takes.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.db import open_database
from app.demos import resolve_demos
from app.jobs.kinds import JobParamsError, Registry
from app.jobs.queue import enqueue
from app.jobs.worker import Worker, default_worker_id
from app.models import Job, JobStatus, utcnow
from app.settings import Settings


def parse_param(text: str) -> tuple[str, Any]:
    """`key=value` → (key, value): the value parsed as JSON when it parses, else the string."""
    key, separator, raw = text.partition("=")
    key = key.strip()
    if not separator or not key:
        raise JobParamsError(f"a parameter is key=value, got {text!r}", [(text, "not key=value")])
    try:
        value: Any = json.loads(raw)
    except ValueError:
        value = raw
    return key, value


def nest_params(params: Mapping[str, Any] | Iterable[tuple[str, Any]]) -> dict[str, Any]:
    """Dotted keys (`demos.source`) into nested dicts; plain keys and nested values kept."""
    items = params.items() if isinstance(params, Mapping) else params
    nested: dict[str, Any] = {}
    for key, value in items:
        parts = str(key).split(".")
        target = nested
        for depth, part in enumerate(parts[:-1]):
            existing = target.setdefault(part, {})
            if not isinstance(existing, dict):
                name = ".".join(parts[: depth + 1])
                raise JobParamsError(
                    f"parameter {name} is given both as a value and as a group",
                    [(name, "given both as a value and as a group")],
                )
            target = existing
        leaf = parts[-1]
        if isinstance(value, Mapping) and isinstance(target.get(leaf), dict):
            target[leaf].update(nest_params(value))
        else:
            target[leaf] = nest_params(value) if isinstance(value, Mapping) else value
    return nested


def submit_job(
    session: Session,
    kinds: Registry,
    kind: str,
    params: Mapping[str, Any],
    created_by_id: int | None = None,
    parent_id: int | None = None,
    max_attempts: int = 3,
    priority: int = 0,
) -> Job:
    """Validate, freeze the demo selection, and queue a job (the caller commits).

    Raises `JobParamsError` (its `problems` name the fields) for an unknown kind, parameters
    that do not fit, a selection matching no episode, or a reference the kind's check refuses."""
    job_kind = kinds.get_kind(kind)
    parsed = job_kind.parse_params(nest_params(params))
    if job_kind.check is not None:
        job_kind.check(session, parsed)
    demo_ids = resolve_demos(session, parsed)
    return enqueue(
        session,
        job_kind,
        parsed.model_dump(mode="json"),
        demo_episode_ids=demo_ids,
        created_by_id=created_by_id,
        max_attempts=max_attempts,
        parent_id=parent_id,
        priority=priority,
    )


FINISHED = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})


class NoSuchJob(LookupError):
    """`run_job_in_process` was given the id of no job."""


FOLLOW_POLL_S = 0.5
"""How often a job that a worker runs is read back while it is followed."""


def run_job_in_process(
    settings: Settings,
    kinds: Registry,
    job_id: int,
    on_progress: Callable[[dict[str, Any]], None] | None = None,
    *,
    session_factory: sessionmaker[Session] | None = None,
    stop: threading.Event | None = None,
    on_follow: Callable[[Job], None] | None = None,
) -> Job:
    """Run the job `job_id` to its end; its `Job` row then.

    The job runs here, as a worker would, only if this process claims it. A job that some
    worker claimed first (or that had ended already) is followed instead: read back every
    `FOLLOW_POLL_S`, its stored progress handed to `on_progress` as it changes (`on_follow`
    told once, with the row, when following starts), until it ends; should it go back to the
    queue meanwhile (its worker stopped), it is claimed again. So a command beside a worker
    never races it into a failure, and no job runs twice.

    `stop`, once set, stops the job as a worker's shutdown does when it runs here (it goes back
    to the queue, its checkpoint kept for whoever runs it next), and stops following one that a
    worker runs (it goes on there): the row returned then is not finished. Raises `NoSuchJob`."""
    if session_factory is None:
        with open_database(settings.database_url) as sessions:
            return run_job_in_process(
                settings,
                kinds,
                job_id,
                on_progress,
                session_factory=sessions,
                stop=stop,
                on_follow=on_follow,
            )
    worker = Worker(settings, session_factory, kinds, worker_id=f"{default_worker_id()}:in-process")
    stopping = stop if stop is not None else threading.Event()
    worker.stopping = stopping
    followed = False
    shown: dict[str, Any] | None = None
    while True:
        if worker.claim(job_id) is not None:
            worker.execute(job_id, on_progress)
            with session_factory() as session:
                return session.get_one(Job, job_id)
        with session_factory() as session:
            job = session.get(Job, job_id)
        if job is None:
            raise NoSuchJob(f"no job with id {job_id}")
        if job.status in FINISHED:
            return job
        if job.status == JobStatus.RUNNING:
            if not followed and on_follow is not None:
                on_follow(job)
            followed = True
            if job.progress and job.progress != shown and on_progress is not None:
                on_progress(job.progress)
            shown = job.progress
        if stopping.wait(FOLLOW_POLL_S):
            return job


def cancel_job(session: Session, job: Job) -> Job:
    """Cancel a queued job now; ask a running one to stop. Finished jobs are left as they are.
    The caller commits."""
    if job.status == JobStatus.QUEUED:
        job.status = JobStatus.CANCELLED
        job.finished_at = utcnow()
        job.cancel_requested = True
    elif job.status == JobStatus.RUNNING:
        job.cancel_requested = True
    session.flush()
    return job


def job_dict(job: Job, *, with_log: bool = True) -> dict[str, Any]:
    """A job as the JSON API and `jobs show --json` describe it."""
    described: dict[str, Any] = {
        "id": job.id,
        "kind": job.kind,
        "status": job.status.value,
        "params": job.params,
        "demo_episode_ids": job.demo_episode_ids,
        "progress": job.progress or {},
        "result": job.result,
        "error": job.error,
        "attempts": job.attempts,
        "max_attempts": job.max_attempts,
        "priority": job.priority,
        "cancel_requested": job.cancel_requested,
        "claimed_by": job.claimed_by,
        "parent_id": job.parent_id,
        "created_by_id": job.created_by_id,
        "created_at": _iso(job.created_at),
        "started_at": _iso(job.started_at),
        "finished_at": _iso(job.finished_at),
        "heartbeat_at": _iso(job.heartbeat_at),
    }
    if with_log:
        described["log"] = job.log or ""
    return described


def _iso(moment: Any) -> str | None:
    return None if moment is None else moment.isoformat()
