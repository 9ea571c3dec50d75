"""The calls the three faces of the job system share (the JSON API, the command line, the admin
console): submit a job, run one in this process, cancel one, describe one.

- `submit_job(session, kinds, kind, params, created_by_id=None, parent_id=None)` finds `kind` in
  the registry `kinds` (`app.tasks.KINDS`), checks `params` against its pydantic model (a
  `JobParamsError` naming the field when they do not fit), resolves the demo selection
  (`demos.*`, `app.demos.resolve_demos`) into the episode ids it matches *now* and freezes them
  into `jobs.demo_episode_ids` (a selection matching nothing is a `JobParamsError` naming
  `demos`), runs the kind's own checks (a policy id that exists, of the right game), and queues
  the job. The caller commits. `params` may be nested (`{"demos": {"source": "human"}}`) or
  use dotted keys (`{"demos.source": "human"}`), as the command line and HTML forms send them.
- `run_job_in_process(settings, kinds, job_id, on_progress=None)` claims that queued job and
  runs it here exactly as a worker would (`app.jobs.worker.Worker.execute`: heartbeat, progress,
  log, outcome), returning the finished `Job` row.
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
    )


class JobNotQueued(RuntimeError):
    """`run_job_in_process` was given a job that is not waiting in the queue."""


def run_job_in_process(
    settings: Settings,
    kinds: Registry,
    job_id: int,
    on_progress: Callable[[dict[str, Any]], None] | None = None,
    *,
    session_factory: sessionmaker[Session] | None = None,
    stop: threading.Event | None = None,
) -> Job:
    """Claim the queued job `job_id` and run it in this process as a worker would; the finished
    `Job` row. `stop`, once set, stops the job as a worker's shutdown does (it goes back to the
    queue, its checkpoint kept for whoever runs it next)."""
    if session_factory is None:
        with open_database(settings.database_url) as sessions:
            return run_job_in_process(
                settings, kinds, job_id, on_progress, session_factory=sessions, stop=stop
            )
    worker = Worker(settings, session_factory, kinds, worker_id=f"{default_worker_id()}:in-process")
    if stop is not None:
        worker.stopping = stop
    if worker.claim(job_id) is None:
        with session_factory() as session:
            job = session.get(Job, job_id)
            state = "does not exist" if job is None else f"is {job.status.value}"
        raise JobNotQueued(f"job {job_id} {state}, not queued")
    worker.execute(job_id, on_progress)
    with session_factory() as session:
        return session.get_one(Job, job_id)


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


FINISHED = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})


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
