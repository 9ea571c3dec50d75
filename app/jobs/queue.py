"""Enqueueing: the `jobs` row a worker (`app.jobs.worker`) will claim.

`enqueue(session, kind, params, priority=0)` checks a job's parameters against its kind and adds
the row (workers claim the highest `priority` first, the oldest among equals);
`app.jobs.submit.submit_job` is the entry point the API, the command line and the console call
(it finds the kind in the registry it is given and freezes the demo selection first).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy.orm import Session

from app.jobs.kinds import JobKind
from app.models import Job, JobStatus


def enqueue(
    session: Session,
    kind: JobKind,
    params: dict[str, Any] | None = None,
    demo_episode_ids: Sequence[Any] = (),
    created_by_id: int | None = None,
    max_attempts: int = 3,
    parent_id: int | None = None,
    priority: int = 0,
) -> Job:
    """Validate and queue a job (the caller commits). Raises `JobParamsError`."""
    parsed = kind.parse_params(params or {})
    job = Job(
        kind=kind.name,
        status=JobStatus.QUEUED,
        params=parsed.model_dump(mode="json"),
        demo_episode_ids=list(demo_episode_ids),
        created_by_id=created_by_id,
        max_attempts=max_attempts,
        parent_id=parent_id,
        priority=priority,
    )
    session.add(job)
    session.flush()
    return job
