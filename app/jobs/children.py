"""Fan-out: a job whose children are jobs of their own (`parent_id` set), so that every worker of
the queue may take one.

The parent submits its children (`submit_job` with `parent_id`), finding those of an earlier
attempt by `children_of` first so that a parent whose worker stopped or died submits none again.
`wait_for_children` then waits for all of them, handing their rows to the kind's `report` at
every look; while a child waits in the queue the parent runs it itself, in a helper worker of
its own process (a worker busy with the parent is not idle, and a parent run by `jobs run`
without any worker still ends). A stop of the parent stops that child too (it goes back to the
queue, its checkpoint kept); cancelling the parent cancels its unfinished children.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from typing import TypeVar

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.jobs.kinds import JobContext, JobStopped
from app.jobs.submit import FINISHED, cancel_job
from app.jobs.worker import Worker, default_worker_id
from app.models import Job, JobStatus

Key = TypeVar("Key")
"""What tells a parent's children apart (a sweep's α)."""


def children_of(session: Session, parent_id: int) -> list[Job]:
    """The parent's children, oldest first."""
    return list(session.scalars(select(Job).where(Job.parent_id == parent_id).order_by(Job.id)))


def child_jobs(context: JobContext) -> dict[int, Job]:
    with context.session_factory() as session:
        jobs = {job.id: job for job in children_of(session, context.job_id)}
        session.expunge_all()
    return jobs


def cancel_children(context: JobContext) -> None:
    with context.session_factory() as session:
        for job in children_of(session, context.job_id):
            if job.status not in FINISHED:
                cancel_job(session, job)
        session.commit()


def cancel_requested(context: JobContext) -> bool:
    with context.session_factory() as session:
        return bool(session.scalar(select(Job.cancel_requested).where(Job.id == context.job_id)))


def helper_worker(context: JobContext) -> Worker:
    """A worker in this process for the parent's children, running the parent's kinds."""
    return Worker(
        context.settings,
        context.session_factory,
        context.kinds,
        worker_id=f"{default_worker_id()}:for-job-{context.job_id}",
    )


def run_child_here(context: JobContext, job_id: int, on_beat: Callable[[], object]) -> None:
    """Claim the queued child `job_id` and run it in this process as a worker would, calling
    `on_beat` once a heartbeat meanwhile; a stop of the parent stops it too (it goes back to the
    queue, its checkpoint kept)."""
    helper = helper_worker(context)
    if helper.claim(job_id) is None:
        return  # another worker took it first
    finished = threading.Event()

    def watch() -> None:
        last_beat = time.monotonic()
        while not finished.wait(0.2):
            if context.should_stop():
                helper.stopping.set()
                return
            if time.monotonic() - last_beat >= context.settings.worker_heartbeat_s:
                on_beat()
                last_beat = time.monotonic()

    watcher = threading.Thread(target=watch, name=f"parent-{context.job_id}", daemon=True)
    watcher.start()
    try:
        helper.execute(job_id)
    finally:
        finished.set()
        watcher.join()


def wait_for_children(
    context: JobContext,
    children: Mapping[Key, int],
    report: Callable[[dict[Key, Job]], None],
    name: Callable[[Key], str],
) -> dict[Key, Job]:
    """Every child (key → child job id in `children`) once all succeeded; runs queued ones here
    meanwhile, in the order of `children`. `report` receives the children's rows by key at every
    look, `name` words a key in errors. Raises `JobStopped` (cancelling the children when the
    parent was cancelled) or `RuntimeError` if a child failed or was cancelled."""
    poll_s = min(1.0, context.settings.worker_poll_s)

    def look() -> dict[Key, Job]:
        jobs = child_jobs(context)
        by_key = {key: jobs[job_id] for key, job_id in children.items()}
        report(by_key)
        return by_key

    while True:
        if context.should_stop():
            if cancel_requested(context):
                cancel_children(context)
                context.log("cancelled, and so are its unfinished children")
            raise JobStopped
        by_key = look()
        broken = [
            (key, job)
            for key, job in by_key.items()
            if job.status in (JobStatus.FAILED, JobStatus.CANCELLED)
        ]
        if broken:
            key, job = broken[0]
            raise RuntimeError(
                f"child job {job.id} ({name(key)}) {job.status.value}: {job.error or ''}"
            )
        if all(job.status == JobStatus.SUCCEEDED for job in by_key.values()):
            return by_key
        queued = [job.id for job in by_key.values() if job.status == JobStatus.QUEUED]
        if queued and not context.should_stop():
            run_child_here(context, queued[0], look)
        else:
            # A child whose worker died goes back to the queue even when this worker is the
            # only one (busy with the parent, it does not look for stale jobs otherwise).
            helper_worker(context).requeue_stale()
            time.sleep(poll_s)
