"""The job queue: the kinds a worker runs, and how to enqueue a job.

`KINDS` lists every job kind by name, from explicit imports: adding a kind is importing it here
and adding it to the tuple. `enqueue(...)` checks a job's parameters against its kind and adds
the `jobs` row a worker (`app.jobs.worker`) will claim; `app.jobs.submit.submit_job` is the
entry point the API, the command line and the console call (it also freezes the demo selection).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from sqlalchemy.orm import Session

from app.jobs.kinds import NOOP, SLEEP, JobKind, JobParamsError
from app.models import Job, JobStatus
from app.tasks.clips import RENDER_CLIPS
from app.tasks.evaluation import EVALUATE
from app.tasks.judge import JUDGE
from app.tasks.recording import EXPORT_DEMOS, RECORD_DEMOS
from app.tasks.reproduce import REPRODUCE
from app.tasks.sweep import SWEEP_ALPHA
from app.tasks.training import TRAIN_DDPG, TRAIN_DQN, TRAIN_GAIL, TRAIN_STUDENT


def _by_name(kinds: Iterable[JobKind]) -> dict[str, JobKind]:
    indexed: dict[str, JobKind] = {}
    for kind in kinds:
        if kind.name in indexed:
            raise ValueError(f"job kind {kind.name!r} is listed twice")
        indexed[kind.name] = kind
    return indexed


KINDS: dict[str, JobKind] = _by_name(
    (
        NOOP,
        SLEEP,
        TRAIN_DQN,
        TRAIN_DDPG,
        TRAIN_STUDENT,
        TRAIN_GAIL,
        EVALUATE,
        RECORD_DEMOS,
        EXPORT_DEMOS,
        RENDER_CLIPS,
        SWEEP_ALPHA,
        REPRODUCE,
        JUDGE,
    )
)


def get_kind(name: str) -> JobKind:
    if name not in KINDS:
        message = f"unknown job kind {name!r}; known: {', '.join(sorted(KINDS))}"
        raise JobParamsError(message, [("kind", message)])
    return KINDS[name]


def enqueue(
    session: Session,
    kind: str,
    params: dict[str, Any] | None = None,
    demo_episode_ids: Sequence[Any] = (),
    created_by_id: int | None = None,
    max_attempts: int = 3,
    parent_id: int | None = None,
) -> Job:
    """Validate and queue a job (the caller commits). Raises `JobParamsError`."""
    parsed = get_kind(kind).parse_params(params or {})
    job = Job(
        kind=kind,
        status=JobStatus.QUEUED,
        params=parsed.model_dump(mode="json"),
        demo_episode_ids=list(demo_episode_ids),
        created_by_id=created_by_id,
        max_attempts=max_attempts,
        parent_id=parent_id,
    )
    session.add(job)
    session.flush()
    return job
