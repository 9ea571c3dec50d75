"""The job queue: validated enqueueing, atomic claims, heartbeats, stale-job recovery,
cancellation, failures, and a real worker process stopping cleanly on SIGTERM."""

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, update
from sqlalchemy.orm import Session, sessionmaker

from app.db import make_session_factory
from app.jobs.kinds import JobContext, JobKind, JobParams, JobParamsError
from app.jobs.queue import KINDS, enqueue
from app.jobs.worker import Worker
from app.models import Job, JobStatus, utcnow
from app.settings import Settings
from tests.conftest import PROJECT_ROOT

WAIT_S = 20.0


@pytest.fixture
def sessions(migrated_engine: Engine) -> sessionmaker[Session]:
    return make_session_factory(migrated_engine)


@pytest.fixture
def fast_settings(settings: Settings) -> Settings:
    return settings.model_copy(
        update={"worker_heartbeat_s": 0.05, "worker_stale_s": 0.5, "worker_poll_s": 0.05}
    )


def add_job(sessions: sessionmaker[Session], kind: str, **params: Any) -> int:
    with sessions() as session:
        job = enqueue(session, kind, params)
        session.commit()
        return job.id


def job(sessions: sessionmaker[Session], job_id: int) -> Job:
    with sessions() as session:
        return session.get_one(Job, job_id)


def wait_for(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"gave up after {WAIT_S} s waiting for {what}")
        time.sleep(0.02)


def test_enqueue_validates_kind_and_parameters(sessions: sessionmaker[Session]) -> None:
    with sessions() as session:
        with pytest.raises(JobParamsError, match="unknown job kind 'train_everything'"):
            enqueue(session, "train_everything", {})
        with pytest.raises(JobParamsError, match="seconds"):
            enqueue(session, "sleep", {"seconds": -1})
        with pytest.raises(JobParamsError, match="colour"):
            enqueue(session, "sleep", {"seconds": 1, "colour": "red"})
        queued = enqueue(session, "noop", {"echo": {"a": 1}}, demo_episode_ids=["e1", "e2"])
        session.commit()
        assert (queued.status, queued.attempts, queued.demo_episode_ids) == (
            JobStatus.QUEUED,
            0,
            ["e1", "e2"],
        )


def test_a_job_runs_to_success_with_its_result(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "noop", echo=[1, "two"])
    worker = Worker(fast_settings, sessions, worker_id="w1")
    assert worker.run_once() == JobStatus.SUCCEEDED
    done = job(sessions, job_id)
    assert done.status == JobStatus.SUCCEEDED
    assert done.result == {"echo": [1, "two"]}
    assert (done.attempts, done.claimed_by) == (1, "w1")
    assert done.started_at is not None and done.finished_at is not None
    assert done.finished_at >= done.started_at
    assert worker.run_once() is None


def test_jobs_are_claimed_oldest_first_and_each_exactly_once(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_ids = [add_job(sessions, "noop", echo=i) for i in range(12)]
    claims: dict[str, list[int]] = {}
    start = threading.Barrier(3)

    def claim_all(worker_id: str) -> None:
        worker = Worker(fast_settings, sessions, worker_id=worker_id)
        start.wait()
        mine = claims.setdefault(worker_id, [])
        while (claimed := worker.claim()) is not None:
            mine.append(claimed)

    threads = [threading.Thread(target=claim_all, args=(f"w{i}",)) for i in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    everything = [job_id for ids in claims.values() for job_id in ids]
    assert sorted(everything) == job_ids
    for ids in claims.values():
        assert ids == sorted(ids)
    for job_id in job_ids:
        assert job(sessions, job_id).status == JobStatus.RUNNING


def test_a_running_job_heartbeats_and_reports_progress(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "sleep", seconds=0.6, step_s=0.02)
    worker = Worker(fast_settings, sessions)
    runner = threading.Thread(target=worker.run_once)
    runner.start()
    wait_for(lambda: job(sessions, job_id).progress.get("elapsed_s", 0) > 0, "progress")
    first_beat = job(sessions, job_id).heartbeat_at
    wait_for(lambda: job(sessions, job_id).heartbeat_at > first_beat, "a later heartbeat")
    runner.join()
    assert job(sessions, job_id).status == JobStatus.SUCCEEDED


def test_a_job_of_a_dead_worker_is_requeued_then_failed_after_its_attempts(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "noop")
    dead = Worker(fast_settings, sessions, worker_id="dead")
    assert dead.claim() == job_id
    long_ago = utcnow() - timedelta(seconds=60)
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(heartbeat_at=long_ago))
        session.commit()

    survivor = Worker(fast_settings, sessions, worker_id="survivor")
    assert survivor.requeue_stale() == 1
    requeued = job(sessions, job_id)
    assert (requeued.status, requeued.claimed_by, requeued.attempts) == (JobStatus.QUEUED, None, 1)

    with sessions() as session:
        session.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(status=JobStatus.RUNNING, attempts=3, heartbeat_at=long_ago)
        )
        session.commit()
    survivor.requeue_stale()
    failed = job(sessions, job_id)
    assert failed.status == JobStatus.FAILED
    assert "stopped responding" in (failed.error or "")


def test_a_fresh_heartbeat_is_not_stale(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "noop")
    Worker(fast_settings, sessions, worker_id="alive").claim()
    assert Worker(fast_settings, sessions).requeue_stale() == 0
    assert job(sessions, job_id).status == JobStatus.RUNNING


def test_cancelling_a_running_job(sessions: sessionmaker[Session], fast_settings: Settings) -> None:
    job_id = add_job(sessions, "sleep", seconds=30)
    worker = Worker(fast_settings, sessions)
    outcome: list[JobStatus | None] = []
    runner = threading.Thread(target=lambda: outcome.append(worker.run_once()))
    runner.start()
    wait_for(lambda: job(sessions, job_id).status == JobStatus.RUNNING, "the job to run")
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(cancel_requested=True))
        session.commit()
    runner.join(WAIT_S)
    assert outcome == [JobStatus.CANCELLED]
    assert job(sessions, job_id).status == JobStatus.CANCELLED


class ExplodeParams(JobParams):
    message: str


def explode(context: JobContext, params: ExplodeParams) -> dict[str, Any]:
    raise ValueError(params.message)


def test_a_failing_job_records_its_error_and_the_worker_carries_on(
    sessions: sessionmaker[Session], fast_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(KINDS, "explode", JobKind("explode", ExplodeParams, explode))
    bad = add_job(sessions, "explode", message="the reactor melted")
    good = add_job(sessions, "noop")
    worker = Worker(fast_settings, sessions)
    assert worker.run_once() == JobStatus.FAILED
    assert worker.run_once() == JobStatus.SUCCEEDED
    failed = job(sessions, bad)
    assert failed.status == JobStatus.FAILED
    assert "ValueError: the reactor melted" in (failed.error or "")
    assert job(sessions, good).status == JobStatus.SUCCEEDED


def test_a_worker_that_lost_its_job_stops_it_and_does_not_overwrite_the_outcome(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "sleep", seconds=30, step_s=0.02)
    slow = Worker(fast_settings, sessions, worker_id="slow")
    runner = threading.Thread(target=slow.run_once)
    runner.start()
    wait_for(lambda: job(sessions, job_id).progress.get("elapsed_s", 0) > 0, "the job to run")
    # Another worker presumed "slow" dead and took the job over, with its own heartbeat and
    # progress: nothing "slow" writes from now on may land.
    with sessions() as session:
        session.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(claimed_by="successor", progress={"by": "successor"})
        )
        session.commit()
    taken_over = job(sessions, job_id)
    took_over_at = time.monotonic()
    runner.join(WAIT_S)
    assert not runner.is_alive(), "the worker never noticed that its job was taken over"
    # It noticed at a heartbeat (every 0.05 s here), not at the end of the 30 s job.
    assert time.monotonic() - took_over_at < 5.0
    after = job(sessions, job_id)
    assert (after.status, after.claimed_by, after.attempts) == (JobStatus.RUNNING, "successor", 1)
    assert after.heartbeat_at == taken_over.heartbeat_at
    assert after.progress == {"by": "successor"}
    assert (after.finished_at, after.result, after.error) == (None, None, None)
    assert after.log == taken_over.log


def start_worker_process(settings: Settings) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        "HUMANLIKE_DATABASE_URL": settings.database_url,
        "HUMANLIKE_DATA_DIR": str(settings.data_dir),
        "HUMANLIKE_WORKER_POLL_S": "0.05",
        "HUMANLIKE_WORKER_HEARTBEAT_S": "0.1",
    }
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", "worker", "--id", "process-worker"],
        cwd=PROJECT_ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


def test_sigterm_hands_the_running_job_back_and_stops_the_process(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    finished = add_job(sessions, "noop", echo="first")
    long_job = add_job(sessions, "sleep", seconds=60)
    process = start_worker_process(settings)
    try:
        wait_for(lambda: job(sessions, long_job).status == JobStatus.RUNNING, "the long job")
        assert job(sessions, finished).status == JobStatus.SUCCEEDED
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=WAIT_S)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output.decode()
    handed_back = job(sessions, long_job)
    assert (handed_back.status, handed_back.claimed_by, handed_back.attempts) == (
        JobStatus.QUEUED,
        None,
        0,
    )


def test_a_killed_worker_process_loses_its_job_to_a_survivor(
    sessions: sessionmaker[Session], settings: Settings, fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "sleep", seconds=60)
    process = start_worker_process(settings)
    try:
        wait_for(lambda: job(sessions, job_id).status == JobStatus.RUNNING, "the job to run")
        process.kill()
        process.wait(timeout=WAIT_S)
    finally:
        if process.poll() is None:
            process.kill()
    survivor = Worker(fast_settings, sessions, worker_id="survivor")
    wait_for(lambda: survivor.requeue_stale() > 0, "the dead worker's job to go stale")
    recovered = job(sessions, job_id)
    assert (recovered.status, recovered.claimed_by, recovered.attempts) == (
        JobStatus.QUEUED,
        None,
        1,
    )
