"""The worker: claims queued jobs from the database, runs them, and survives its peers' deaths.

`humanlike worker` runs `Worker.run_forever()`; any number of workers may share one database
(`docker compose up --scale worker=4`). The loop:

1. Requeue stale jobs: a `running` job whose heartbeat is older than `HUMANLIKE_WORKER_STALE_S`
   lost its worker (killed, machine gone). It goes back to `queued`, or to `failed` once it has
   used up `max_attempts`.
2. Claim the queued job of the highest `priority`, the oldest among equals, atomically: one
   `UPDATE jobs SET status='running' ... WHERE id = (SELECT id ... WHERE status='queued' ORDER BY
   priority DESC, created_at LIMIT 1 FOR UPDATE SKIP LOCKED) AND status='queued' RETURNING id`
   (the jobs opening a study queues sit below those submitted by hand). On PostgreSQL `SKIP
   LOCKED` lets concurrent workers pass each other's candidate rows; SQLite ignores `FOR UPDATE`
   but runs one writer at a time, and the repeated `status='queued'` condition makes a lost race
   claim nothing.
3. Run the job's kind (from the `Registry` the worker was given, `app.tasks.KINDS`) while a
   heartbeat thread stamps `heartbeat_at` every `HUMANLIKE_WORKER_HEARTBEAT_S`, stores reported
   progress, and watches `cancel_requested`.
4. Record the outcome: `succeeded` with the result, `failed` with the error (the traceback, also
   appended to the job's log), or `cancelled`. The lines a job logs (`JobContext.log`) are
   appended to `jobs.log` at each heartbeat and at the end.
   Every final write is conditional on this worker still owning the job, so a worker that was
   presumed dead and requeued cannot overwrite its successor's work.

`release_jobs_of(worker_id)` is for a supervisor that saw its worker die (`humanlike run`): the
dead worker's running jobs are requeued (or failed after `max_attempts`) at once.

SIGTERM or SIGINT stops the loop: the running job is asked to stop (`should_stop()`), is put back
in the queue for another worker, and the process exits. While the database is unreachable the
loop logs and retries.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import threading
import traceback
import uuid
from collections.abc import Callable
from datetime import timedelta
from types import FrameType
from typing import Any

from sqlalchemy import ColumnElement, and_, select, update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.db import updated_rows
from app.jobs.kinds import LOG_LIMIT, JobContext, JobParamsError, JobStopped, Registry
from app.models import Job, JobStatus, utcnow
from app.settings import Settings

log = logging.getLogger(__name__)


def default_worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


def append_log(log_text: str, lines: str) -> str:
    """`log_text` with `lines` appended, cut to its last `LOG_LIMIT` characters (at a line
    start when there is one in the kept part)."""
    combined = log_text + lines
    if len(combined) <= LOG_LIMIT:
        return combined
    tail = combined[-LOG_LIMIT:]
    newline = tail.find("\n")
    return tail[newline + 1 :] if 0 <= newline < len(tail) - 1 else tail


class _Heartbeat(threading.Thread):
    """Stamps the job's heartbeat, writes progress and log lines, and notices cancellation or lost
    ownership."""

    def __init__(self, worker: Worker, job_id: int) -> None:
        super().__init__(name=f"heartbeat-{job_id}", daemon=True)
        self.worker = worker
        self.job_id = job_id
        self.done = threading.Event()
        self.cancelled = threading.Event()
        self.lost = threading.Event()
        self._progress: dict[str, Any] | None = None
        self._log_lines: list[str] = []
        self._lock = threading.Lock()

    def report_progress(self, progress: dict[str, Any]) -> None:
        with self._lock:
            self._progress = dict(progress)

    def log(self, line: str) -> None:
        with self._lock:
            self._log_lines.append(line.rstrip("\n") + "\n")

    def take(self) -> tuple[dict[str, Any] | None, str]:
        """The progress and log lines reported since the last beat."""
        with self._lock:
            progress, self._progress = self._progress, None
            lines, self._log_lines = "".join(self._log_lines), []
        return progress, lines

    def beat(self) -> None:
        progress, lines = self.take()
        values: dict[str, Any] = {"heartbeat_at": utcnow()}
        if progress is not None:
            values["progress"] = progress
        with self.worker.session_factory() as session:
            if lines:
                current = session.scalar(select(Job.log).where(Job.id == self.job_id)) or ""
                values["log"] = append_log(current, lines)
            owned = self.worker._owned(Job.id == self.job_id)
            claimed = updated_rows(session.execute(update(Job).where(owned).values(**values)))
            cancel = session.scalar(select(Job.cancel_requested).where(Job.id == self.job_id))
            session.commit()
        if not claimed:
            self.lost.set()
        if cancel:
            self.cancelled.set()

    def run(self) -> None:
        while not self.done.wait(self.worker.settings.worker_heartbeat_s):
            try:
                self.beat()
            except OperationalError as error:
                log.warning("heartbeat of job %s failed: %s", self.job_id, error)


class Worker:
    def __init__(
        self,
        settings: Settings,
        session_factory: sessionmaker[Session],
        kinds: Registry,
        worker_id: str | None = None,
    ) -> None:
        self.settings = settings
        self.session_factory = session_factory
        self.kinds = kinds
        self.worker_id = worker_id or default_worker_id()
        self.stopping = threading.Event()
        self._torch_configured = False

    def _owned(self, *conditions: Any) -> Any:
        return and_(Job.claimed_by == self.worker_id, Job.status == JobStatus.RUNNING, *conditions)

    def requeue_stale(self) -> int:
        """Return jobs of dead workers to the queue (or fail them after `max_attempts`)."""
        cutoff = utcnow() - timedelta(seconds=self.settings.worker_stale_s)
        requeued, failed = _requeue_or_fail(
            self.session_factory,
            (Job.status == JobStatus.RUNNING) & (Job.heartbeat_at < cutoff),
            "its worker stopped responding on every attempt",
        )
        if failed or requeued:
            log.warning("stale jobs: %d requeued, %d failed", requeued, failed)
        return requeued + failed

    def claim(self, job_id: int | None = None) -> int | None:
        """Atomically take the queued job of the highest priority, the oldest among equals (or the
        job `job_id`, if it is queued); its id, or None when there is none to take."""
        query = select(Job.id).where(Job.status == JobStatus.QUEUED)
        if job_id is not None:
            query = query.where(Job.id == job_id)
        candidate = (
            query.order_by(Job.priority.desc(), Job.created_at, Job.id)
            .limit(1)
            .with_for_update(skip_locked=True)
            .scalar_subquery()
        )
        now = utcnow()
        with self.session_factory() as session:
            job_id = session.execute(
                update(Job)
                .where(Job.id == candidate, Job.status == JobStatus.QUEUED)
                .values(
                    status=JobStatus.RUNNING,
                    claimed_by=self.worker_id,
                    heartbeat_at=now,
                    started_at=now,
                    attempts=Job.attempts + 1,
                    error=None,
                )
                .returning(Job.id)
            ).scalar_one_or_none()
            session.commit()
        return job_id

    def _finish(self, job_id: int, status: JobStatus, log_lines: str, **values: Any) -> None:
        with self.session_factory() as session:
            if log_lines:
                current = session.scalar(select(Job.log).where(Job.id == job_id)) or ""
                values["log"] = append_log(current, log_lines)
            done = updated_rows(
                session.execute(
                    update(Job)
                    .where(self._owned(Job.id == job_id))
                    .values(status=status, heartbeat_at=utcnow(), **values)
                )
            )
            session.commit()
        if not done:
            log.warning("job %s was taken from this worker; its outcome is dropped", job_id)

    def configure_torch(self) -> None:
        """Torch's thread count for this worker's jobs (`HUMANLIKE_TORCH_THREADS`), set once."""
        if not self._torch_configured:
            import torch  # here: only the kinds that train or play policies need torch

            torch.set_num_threads(self.settings.torch_threads)
            self._torch_configured = True

    def execute(
        self, job_id: int, on_progress: Callable[[dict[str, Any]], None] | None = None
    ) -> JobStatus:
        """Run a claimed job to its end and record the outcome; the status it ended in.

        `on_progress` also receives every progress report (the command line's progress bar)."""
        with self.session_factory() as session:
            job = session.get_one(Job, job_id)
            kind_name, params, demo_ids = job.kind, dict(job.params), list(job.demo_episode_ids)
            attempt = job.attempts
        heartbeat = _Heartbeat(self, job_id)

        def report_progress(progress: dict[str, Any]) -> None:
            heartbeat.report_progress(progress)
            if on_progress is not None:
                on_progress(progress)

        context = JobContext(
            job_id=job_id,
            demo_episode_ids=demo_ids,
            settings=self.settings,
            session_factory=self.session_factory,
            kinds=self.kinds,
            report_progress=report_progress,
            should_stop=lambda: (
                self.stopping.is_set() or heartbeat.cancelled.is_set() or heartbeat.lost.is_set()
            ),
            write_log=heartbeat.log,
        )
        context.log(f"{kind_name} job, attempt {attempt}, on worker {self.worker_id}")
        heartbeat.start()
        status, values, tail = JobStatus.FAILED, dict[str, Any](), ""
        try:
            kind = self.kinds.get_kind(kind_name)
            if kind.uses_torch:
                self.configure_torch()
            result = kind.run(context, kind.parse_params(params))
        except JobStopped:
            if heartbeat.cancelled.is_set():
                status, values, tail = JobStatus.CANCELLED, {"finished_at": utcnow()}, "cancelled"
            else:
                # The worker is stopping: hand the job back without spending one of its attempts.
                status, tail = JobStatus.QUEUED, "stopped; back in the queue"
                values = {"claimed_by": None, "attempts": Job.attempts - 1}
        except JobParamsError as error:
            values, tail = {"finished_at": utcnow(), "error": str(error)}, f"failed: {error}"
        except Exception:
            log.exception("job %s (%s) failed", job_id, kind_name)
            error_text = traceback.format_exc()
            values, tail = {"finished_at": utcnow(), "error": error_text}, f"failed:\n{error_text}"
        else:
            try:
                json.dumps(result)
            except (TypeError, ValueError) as error:
                message = f"the {kind_name} job returned a result that is not JSON: {error}"
                values, tail = {"finished_at": utcnow(), "error": message}, f"failed: {message}"
            else:
                status, values = JobStatus.SUCCEEDED, {"finished_at": utcnow(), "result": result}
                tail = "succeeded"
        finally:
            heartbeat.done.set()
            heartbeat.join()
        progress, lines = heartbeat.take()
        if progress is not None:
            values["progress"] = progress
        context.write_log = None
        stamp = utcnow().strftime("%Y-%m-%dT%H:%M:%SZ")
        lines += f"{stamp} {tail.rstrip()}\n"
        self._finish(job_id, status, log_lines=lines, **values)
        return status

    def run_once(self) -> JobStatus | None:
        """Requeue stale jobs, then claim and run one job; None when there was nothing to do."""
        self.requeue_stale()
        job_id = self.claim()
        if job_id is None:
            return None
        log.info("worker %s runs job %s", self.worker_id, job_id)
        return self.execute(job_id)

    def run_forever(self) -> None:
        log.info("worker %s started", self.worker_id)
        while not self.stopping.is_set():
            try:
                ran = self.run_once()
            except OperationalError as error:
                log.warning("database unavailable, retrying: %s", error)
                ran = None
            if ran is None:
                self.stopping.wait(self.settings.worker_poll_s)
        log.info("worker %s stopped", self.worker_id)

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT stop the loop after handing the running job back."""

        def stop(signum: int, _frame: FrameType | None) -> None:
            log.info("worker %s got signal %d, stopping", self.worker_id, signum)
            self.stopping.set()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)


def release_jobs_of(session_factory: sessionmaker[Session], worker_id: str) -> tuple[int, int]:
    """The worker `worker_id` is known dead (its process was killed or crashed: out of memory,
    a native crash): its running jobs go back to the queue at once, instead of after
    `HUMANLIKE_WORKER_STALE_S`, or to `failed` once they have used up `max_attempts` (a job that
    crashes its worker every time ends there). Returns (requeued, failed)."""
    requeued, failed = _requeue_or_fail(
        session_factory,
        (Job.status == JobStatus.RUNNING) & (Job.claimed_by == worker_id),
        "its worker process died (killed or crashed) on every attempt",
    )
    if failed or requeued:
        log.warning(
            "worker %s died: %d of its jobs requeued, %d failed", worker_id, requeued, failed
        )
    return requeued, failed


def _requeue_or_fail(
    session_factory: sessionmaker[Session], orphaned: ColumnElement[bool], exhausted_error: str
) -> tuple[int, int]:
    """Take the running jobs matched by `orphaned` (jobs whose worker is gone) back from their
    worker, in one transaction: those that have used up `max_attempts` fail with
    `exhausted_error`, the rest go back to the queue. Returns (requeued, failed)."""
    with session_factory() as session:
        failed = updated_rows(
            session.execute(
                update(Job)
                .where(orphaned, Job.attempts >= Job.max_attempts)
                .values(status=JobStatus.FAILED, finished_at=utcnow(), error=exhausted_error)
            )
        )
        requeued = updated_rows(
            session.execute(
                update(Job).where(orphaned).values(status=JobStatus.QUEUED, claimed_by=None)
            )
        )
        session.commit()
    return requeued, failed
