"""The job queue: validated enqueueing, atomic claims, heartbeats, stale-job recovery,
cancellation, failures, and a real worker process stopping cleanly on SIGTERM."""

import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.db import make_session_factory
from app.jobs.kinds import (
    LOG_LIMIT,
    NOOP,
    SLEEP,
    JobContext,
    JobKind,
    JobParams,
    JobParamsError,
    NoopParams,
    Registry,
    run_noop,
)
from app.jobs.queue import enqueue
from app.jobs.worker import Worker, _Heartbeat, append_log, default_worker_id, release_jobs_of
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


KINDS = Registry((NOOP, SLEEP))
"""The engine's built-in kinds: the worker is tested apart from the product's (`app.tasks`)."""


def with_kind(kind: JobKind) -> Registry:
    """The built-in kinds and `kind`."""
    return Registry((*KINDS.values(), kind))


def add_job(
    sessions: sessionmaker[Session], kind: str, kinds: Registry = KINDS, **params: Any
) -> int:
    with sessions() as session:
        job = enqueue(session, kinds.get_kind(kind), params)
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
            KINDS.get_kind("train_everything")
        with pytest.raises(JobParamsError, match="seconds"):
            enqueue(session, SLEEP, {"seconds": -1})
        with pytest.raises(JobParamsError, match="colour"):
            enqueue(session, SLEEP, {"seconds": 1, "colour": "red"})
        queued = enqueue(session, NOOP, {"echo": {"a": 1}}, demo_episode_ids=["e1", "e2"])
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
    worker = Worker(fast_settings, sessions, KINDS, worker_id="w1")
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
        worker = Worker(fast_settings, sessions, KINDS, worker_id=worker_id)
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
    worker = Worker(fast_settings, sessions, KINDS)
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
    dead = Worker(fast_settings, sessions, KINDS, worker_id="dead")
    assert dead.claim() == job_id
    long_ago = utcnow() - timedelta(seconds=60)
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(heartbeat_at=long_ago))
        session.commit()

    survivor = Worker(fast_settings, sessions, KINDS, worker_id="survivor")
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
    Worker(fast_settings, sessions, KINDS, worker_id="alive").claim()
    assert Worker(fast_settings, sessions, KINDS).requeue_stale() == 0
    assert job(sessions, job_id).status == JobStatus.RUNNING


def test_cancelling_a_running_job(sessions: sessionmaker[Session], fast_settings: Settings) -> None:
    job_id = add_job(sessions, "sleep", seconds=30)
    worker = Worker(fast_settings, sessions, KINDS)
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
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    kinds = with_kind(JobKind("explode", ExplodeParams, explode))
    bad = add_job(sessions, "explode", kinds, message="the reactor melted")
    good = add_job(sessions, "noop")
    worker = Worker(fast_settings, sessions, kinds)
    assert worker.run_once() == JobStatus.FAILED
    assert worker.run_once() == JobStatus.SUCCEEDED
    failed = job(sessions, bad)
    assert failed.status == JobStatus.FAILED
    assert "ValueError: the reactor melted" in (failed.error or "")
    assert job(sessions, good).status == JobStatus.SUCCEEDED


def test_a_worker_that_lost_its_job_stops_it_and_does_not_overwrite_the_outcome(
    sessions: sessionmaker[Session], fast_settings: Settings, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="app.jobs.worker")
    job_id = add_job(sessions, "sleep", seconds=30, step_s=0.02)
    slow = Worker(fast_settings, sessions, KINDS, worker_id="slow")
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
    assert f"job {job_id} was taken from this worker; its outcome is dropped" in caplog.text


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
    survivor = Worker(fast_settings, sessions, KINDS, worker_id="survivor")
    wait_for(lambda: survivor.requeue_stale() > 0, "the dead worker's job to go stale")
    recovered = job(sessions, job_id)
    assert (recovered.status, recovered.claimed_by, recovered.attempts) == (
        JobStatus.QUEUED,
        None,
        1,
    )


def test_the_log_is_cut_to_its_newest_lines_at_a_line_start() -> None:
    assert append_log("a\n", "b\n") == "a\nb\n"
    exactly = "x" * (LOG_LIMIT - 2) + "\n"
    assert append_log(exactly, "\n") == exactly + "\n"  # at the limit: nothing cut
    old = "".join(f"old {index}\n" for index in range(LOG_LIMIT // 6))
    kept = append_log(old, "new line\n")
    assert len(kept) <= LOG_LIMIT and kept.endswith("new line\n")
    assert kept.startswith("old ")  # a whole line, not the end of a cut one
    assert kept == (old + "new line\n")[-len(kept) :]
    one_long_line = "y" * (LOG_LIMIT + 10)
    assert append_log("", one_long_line) == one_long_line[-LOG_LIMIT:]  # no line start to cut at


def test_a_dead_workers_jobs_are_released_at_once_and_failed_after_their_attempts(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    first, second, bystander = (add_job(sessions, "noop") for _ in range(3))
    dead = Worker(fast_settings, sessions, KINDS, worker_id="dead")
    assert (dead.claim(first), dead.claim(second)) == (first, second)
    assert Worker(fast_settings, sessions, KINDS, worker_id="alive").claim(bystander) == bystander
    with sessions() as session:
        session.execute(update(Job).where(Job.id == second).values(attempts=3, max_attempts=3))
        session.commit()
    assert release_jobs_of(sessions, "dead") == (1, 1)
    released, failed, alive = job(sessions, first), job(sessions, second), job(sessions, bystander)
    assert (released.status, released.claimed_by, released.attempts) == (JobStatus.QUEUED, None, 1)
    assert (failed.status, failed.finished_at is not None) == (JobStatus.FAILED, True)
    assert "died (killed or crashed) on every attempt" in (failed.error or "")
    assert (alive.status, alive.claimed_by) == (JobStatus.RUNNING, "alive")
    assert release_jobs_of(sessions, "dead") == (0, 0)


def test_a_stale_job_fails_only_once_it_used_its_last_attempt(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "noop")
    Worker(fast_settings, sessions, KINDS, worker_id="dead").claim()
    long_ago = utcnow() - timedelta(seconds=60)
    with sessions() as session:
        session.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(attempts=2, max_attempts=3, heartbeat_at=long_ago)
        )
        session.commit()
    survivor = Worker(fast_settings, sessions, KINDS, worker_id="survivor")
    assert survivor.requeue_stale() == 1
    assert job(sessions, job_id).status == JobStatus.QUEUED  # 2 of 3 attempts: another try
    assert survivor.claim() == job_id
    assert job(sessions, job_id).attempts == 3
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(heartbeat_at=long_ago))
        session.commit()
    assert survivor.requeue_stale() == 1
    failed = job(sessions, job_id)
    assert (failed.status, failed.finished_at is not None) == (JobStatus.FAILED, True)


def test_a_named_job_is_claimed_only_while_queued(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    older, newer = add_job(sessions, "noop"), add_job(sessions, "noop")
    worker = Worker(fast_settings, sessions, KINDS, worker_id="w")
    assert worker.claim(newer) == newer
    assert worker.claim(newer) is None
    claimed = job(sessions, newer)
    assert (claimed.status, claimed.claimed_by, claimed.attempts) == (JobStatus.RUNNING, "w", 1)
    assert claimed.heartbeat_at is not None and claimed.started_at is not None
    assert job(sessions, older).status == JobStatus.QUEUED


def test_a_job_logs_its_attempt_and_outcome_and_keeps_its_last_progress(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "sleep", seconds=0.2, step_s=0.02)
    progress: list[dict[str, Any]] = []
    worker = Worker(fast_settings, sessions, KINDS, worker_id="logger")
    assert worker.claim() == job_id
    assert worker.execute(job_id, on_progress=progress.append) == JobStatus.SUCCEEDED
    done = job(sessions, job_id)
    lines = done.log.splitlines()
    assert lines[0].endswith("sleep job, attempt 1, on worker logger")
    assert lines[-1].endswith(" succeeded")
    assert progress and done.progress == progress[-1]


def test_stored_parameters_a_kind_refuses_fail_the_job_naming_them(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "sleep", seconds=1)
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(params={"seconds": "long"}))
        session.commit()
    assert Worker(fast_settings, sessions, KINDS).run_once() == JobStatus.FAILED
    failed = job(sessions, job_id)
    assert failed.error is not None and failed.error.startswith("bad parameters for a sleep job")
    assert "seconds" in failed.error and failed.finished_at is not None
    assert failed.log.splitlines()[-1].endswith(f"failed: {failed.error}")


def not_json(context: JobContext, params: JobParams) -> dict[str, Any]:
    return {"when": object()}


def test_a_result_that_is_not_json_fails_the_job(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    kinds = with_kind(JobKind("not_json", JobParams, not_json))
    job_id = add_job(sessions, "not_json", kinds)
    assert Worker(fast_settings, sessions, kinds).run_once() == JobStatus.FAILED
    failed = job(sessions, job_id)
    assert "the not_json job returned a result that is not JSON" in (failed.error or "")
    assert failed.result is None


def test_torch_threads_are_set_once_for_the_kinds_that_use_torch(
    sessions: sessionmaker[Session], fast_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    calls: list[int] = []
    monkeypatch.setattr(torch, "set_num_threads", calls.append)
    kinds = with_kind(JobKind("torch_noop", NoopParams, run_noop, True))
    settings = fast_settings.model_copy(update={"torch_threads": 3})
    worker = Worker(settings, sessions, kinds)
    add_job(sessions, "noop")
    assert worker.run_once() == JobStatus.SUCCEEDED
    assert calls == []
    for _ in range(2):
        add_job(sessions, "torch_noop", kinds)
        assert worker.run_once() == JobStatus.SUCCEEDED
    assert calls == [3]


def test_the_loop_runs_queued_jobs_waits_out_a_database_outage_and_stops(
    sessions: sessionmaker[Session], fast_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    worker = Worker(fast_settings, sessions, KINDS)
    outages = [OperationalError("SELECT 1", {}, Exception("connection refused"))] * 2
    real_requeue = worker.requeue_stale

    def flaky_requeue() -> int:
        if outages:
            raise outages.pop()
        return real_requeue()

    monkeypatch.setattr(worker, "requeue_stale", flaky_requeue)
    job_id = add_job(sessions, "noop")
    loop = threading.Thread(target=worker.run_forever)
    loop.start()
    try:
        wait_for(lambda: job(sessions, job_id).status == JobStatus.SUCCEEDED, "the job")
        assert outages == []
        later = add_job(sessions, "noop")
        wait_for(lambda: job(sessions, later).status == JobStatus.SUCCEEDED, "a later job")
    finally:
        worker.stopping.set()
        loop.join(WAIT_S)
    assert not loop.is_alive()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_stop_the_loop(
    sessions: sessionmaker[Session], fast_settings: Settings, signum: signal.Signals
) -> None:
    worker = Worker(fast_settings, sessions, KINDS)
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        worker.install_signal_handlers()
        signal.raise_signal(signum)
        assert worker.stopping.is_set()
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


class ChattyParams(JobParams):
    lines: int


def chatty(context: JobContext, params: ChattyParams) -> dict[str, Any]:
    """Logs a line, then waits for a heartbeat to store it before the next."""
    for index in range(params.lines):
        context.log(f"chatty line {index}")
        time.sleep(0.2)
    return {}


def test_a_running_jobs_log_keeps_every_line_of_every_beat_and_attempt(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    kinds = with_kind(JobKind("chatty", ChattyParams, chatty))
    job_id = add_job(sessions, "chatty", kinds, lines=4)
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(log="an earlier attempt\n"))
        session.commit()
    assert Worker(fast_settings, sessions, kinds).run_once() == JobStatus.SUCCEEDED
    lines = job(sessions, job_id).log.splitlines()
    assert lines[0] == "an earlier attempt"
    chatter = [line.split(" ", 1)[1] for line in lines if "chatty line" in line]
    assert chatter == [f"chatty line {index}" for index in range(4)]


class CountingEvent(threading.Event):
    def __init__(self) -> None:
        super().__init__()
        self.waits: list[float | None] = []

    def wait(self, timeout: float | None = None) -> bool:
        self.waits.append(timeout)
        if len(self.waits) >= 3:
            self.set()
        return super().wait(timeout)


def waits_of_the_loop(worker: Worker) -> list[float | None]:
    """The timeouts of the loop's first three waits (`CountingEvent` stops it at the third)."""
    worker.stopping = CountingEvent()
    loop = threading.Thread(target=worker.run_forever, daemon=True)
    loop.start()
    try:
        loop.join(WAIT_S)
        assert not loop.is_alive(), "the loop never waited"
    finally:
        worker.stopping.set()
    return worker.stopping.waits


def test_an_idle_loop_waits_one_poll_between_looks_at_the_queue(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    worker = Worker(fast_settings, sessions, KINDS)
    assert waits_of_the_loop(worker) == [fast_settings.worker_poll_s] * 3


def test_the_stale_sweep_leaves_live_and_finished_jobs_on_their_last_attempt_alone(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    live, finished = add_job(sessions, "noop"), add_job(sessions, "noop")
    Worker(fast_settings, sessions, KINDS, worker_id="alive").claim(live)
    with sessions() as session:
        session.execute(update(Job).where(Job.id == live).values(attempts=3, max_attempts=3))
        session.execute(
            update(Job)
            .where(Job.id == finished)
            .values(status=JobStatus.SUCCEEDED, attempts=3, max_attempts=3)
        )
        session.commit()
    assert Worker(fast_settings, sessions, KINDS).requeue_stale() == 0
    assert job(sessions, live).status == JobStatus.RUNNING
    assert job(sessions, finished).status == JobStatus.SUCCEEDED


def test_a_database_outage_is_retried_one_poll_apart_not_in_a_busy_loop(
    sessions: sessionmaker[Session], fast_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    worker = Worker(fast_settings, sessions, KINDS)

    def database_down() -> None:
        raise OperationalError("SELECT 1", {}, Exception("connection refused"))

    monkeypatch.setattr(worker, "run_once", database_down)
    assert waits_of_the_loop(worker) == [fast_settings.worker_poll_s] * 3


def test_the_heartbeat_is_a_daemon_thread_named_after_its_job(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    # A non-daemon heartbeat would keep a worker process alive after its main thread returned.
    heartbeat = _Heartbeat(Worker(fast_settings, sessions, KINDS), 7)
    assert heartbeat.daemon is True
    assert heartbeat.name == "heartbeat-7"


def test_the_heartbeat_hands_over_lines_verbatim_and_no_progress_until_one_is_reported(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    heartbeat = _Heartbeat(Worker(fast_settings, sessions, KINDS), 7)
    assert heartbeat.take() == (None, "")
    heartbeat.log("\n  indented, trailing spaces  \n")
    heartbeat.log("ends in X\n")
    heartbeat.log("no newline")
    assert heartbeat.take() == (None, "\n  indented, trailing spaces  \nends in X\nno newline\n")
    heartbeat.report_progress({"step": 3})
    assert heartbeat.take() == ({"step": 3}, "")
    assert heartbeat.take() == (None, "")


def test_a_beat_on_a_job_with_an_empty_log_stores_exactly_its_lines(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "noop")
    worker = Worker(fast_settings, sessions, KINDS, worker_id="alive")
    assert worker.claim(job_id) == job_id
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(log="", progress=None))
        session.commit()
    heartbeat = _Heartbeat(worker, job_id)
    heartbeat.log("first")
    heartbeat.beat()
    stored = job(sessions, job_id)
    assert (stored.log, stored.progress) == ("first\n", None)
    assert not heartbeat.lost.is_set()


def test_recovered_jobs_are_logged_when_any_was_requeued_or_failed(
    sessions: sessionmaker[Session], fast_settings: Settings, caplog: pytest.LogCaptureFixture
) -> None:
    requeued, failed = add_job(sessions, "noop"), add_job(sessions, "noop")
    dead = Worker(fast_settings, sessions, KINDS, worker_id="dead")
    assert dead.claim(requeued) == requeued
    with caplog.at_level(logging.WARNING, logger="app.jobs.worker"):
        assert release_jobs_of(sessions, "dead") == (1, 0)
    assert "1 of its jobs requeued, 0 failed" in caplog.text
    caplog.clear()
    assert dead.claim(failed) == failed
    long_ago = utcnow() - timedelta(seconds=60)
    with sessions() as session:
        session.execute(
            update(Job)
            .where(Job.id == failed)
            .values(attempts=3, max_attempts=3, heartbeat_at=long_ago)
        )
        session.commit()
    with caplog.at_level(logging.WARNING, logger="app.jobs.worker"):
        assert Worker(fast_settings, sessions, KINDS).requeue_stale() == 1
    assert "stale jobs: 0 requeued, 1 failed" in caplog.text


def test_a_worker_id_names_the_host_the_process_and_six_random_hex_digits() -> None:
    first, second = default_worker_id(), default_worker_id()
    pattern = rf"{re.escape(socket.gethostname())}:{os.getpid()}:[0-9a-f]{{6}}"
    assert re.fullmatch(pattern, first), first
    assert first != second


def report_context(context: JobContext, params: NoopParams) -> dict[str, Any]:
    with context.session_factory() as session:
        kind = session.get_one(Job, context.job_id).kind
    return {
        "job_id": context.job_id,
        "demo_episode_ids": context.demo_episode_ids,
        "data_dir": str(context.settings.data_dir),
        "kind_read_through_its_sessions": kind,
    }


def test_a_job_runs_with_its_own_id_demos_settings_and_database(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    kinds = with_kind(JobKind("report_context", NoopParams, report_context))
    add_job(sessions, "noop")
    job_id = add_job(sessions, "report_context", kinds)
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(demo_episode_ids=["d1", "d2"]))
        session.commit()
    worker = Worker(fast_settings, sessions, kinds)
    assert worker.claim(job_id) == job_id
    assert worker.execute(job_id) == JobStatus.SUCCEEDED
    assert job(sessions, job_id).result == {
        "job_id": job_id,
        "demo_episode_ids": ["d1", "d2"],
        "data_dir": str(fast_settings.data_dir),
        "kind_read_through_its_sessions": "report_context",
    }


def test_a_stopping_worker_hands_its_job_back_without_spending_an_attempt(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "sleep", seconds=30, step_s=0.02)
    worker = Worker(fast_settings, sessions, KINDS, worker_id="stopping")
    assert worker.claim(job_id) == job_id
    outcome: list[JobStatus] = []
    runner = threading.Thread(target=lambda: outcome.append(worker.execute(job_id)))
    runner.start()
    wait_for(lambda: job(sessions, job_id).progress.get("elapsed_s", 0) > 0, "the job to run")
    worker.stopping.set()
    runner.join(WAIT_S)
    assert outcome == [JobStatus.QUEUED]
    handed_back = job(sessions, job_id)
    assert (handed_back.status, handed_back.claimed_by, handed_back.attempts) == (
        JobStatus.QUEUED,
        None,
        0,
    )
    assert handed_back.finished_at is None
    assert handed_back.log.splitlines()[-1].endswith(" stopped; back in the queue")


def test_a_cancelled_job_says_so_last_in_its_log(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    job_id = add_job(sessions, "sleep", seconds=30, step_s=0.02)
    worker = Worker(fast_settings, sessions, KINDS)
    assert worker.claim(job_id) == job_id
    runner = threading.Thread(target=worker.execute, args=(job_id,))
    runner.start()
    wait_for(lambda: job(sessions, job_id).progress.get("elapsed_s", 0) > 0, "the job to run")
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(cancel_requested=True))
        session.commit()
    runner.join(WAIT_S)
    cancelled = job(sessions, job_id)
    assert cancelled.status == JobStatus.CANCELLED
    assert cancelled.log.splitlines()[-1].endswith(" cancelled")


def test_a_job_that_ends_before_its_first_beat_logs_exactly_its_lines_and_is_stamped(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    slow_beats = settings.model_copy(update={"worker_heartbeat_s": 60.0})
    job_id = add_job(sessions, "noop")
    worker = Worker(slow_beats, sessions, KINDS, worker_id="quick")
    assert worker.claim(job_id) == job_id
    assert worker.execute(job_id) == JobStatus.SUCCEEDED
    done = job(sessions, job_id)
    stamp = r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ"
    assert re.fullmatch(
        rf"{stamp} noop job, attempt 1, on worker quick\n{stamp} succeeded\n", done.log
    ), done.log
    # The outcome is stamped as the job's last sign of life, after it finished.
    assert done.heartbeat_at is not None and done.finished_at is not None
    assert done.heartbeat_at >= done.finished_at


def test_the_log_cut_drops_a_leading_newline_and_never_empties_the_log() -> None:
    # The kept part starts exactly at a line break: the break goes, the line stays.
    kept = append_log("head\n", "b" * (LOG_LIMIT - 2) + "\n")
    assert kept == "b" * (LOG_LIMIT - 2) + "\n"
    # One line longer than the limit: its end is kept, not an empty log.
    long_line = "x" * (LOG_LIMIT + 10) + "\n"
    assert append_log("", long_line) == long_line[-LOG_LIMIT:]
    # A break just before the last character: only what follows it is a whole line.
    assert append_log("", "x" * LOG_LIMIT + "\ny") == "y"


def test_a_worker_writes_only_to_its_own_running_job(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    first, second = add_job(sessions, "noop"), add_job(sessions, "noop")
    worker = Worker(fast_settings, sessions, KINDS, worker_id="owner")
    assert (worker.claim(first), worker.claim(second)) == (first, second)
    worker._finish(first, JobStatus.SUCCEEDED, "", finished_at=utcnow())
    assert job(sessions, first).status == JobStatus.SUCCEEDED
    assert job(sessions, second).status == JobStatus.RUNNING  # not every job it ever claimed
    # A job that was failed behind the worker's back (claimed_by still names it) stays failed.
    with sessions() as session:
        session.execute(update(Job).where(Job.id == second).values(status=JobStatus.FAILED))
        session.commit()
    worker._finish(second, JobStatus.SUCCEEDED, "", finished_at=utcnow())
    assert job(sessions, second).status == JobStatus.FAILED


def test_a_claim_takes_the_oldest_by_creation_and_clears_an_earlier_error(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    newer, older = add_job(sessions, "noop"), add_job(sessions, "noop")
    with sessions() as session:
        session.execute(
            update(Job)
            .where(Job.id == older)
            .values(created_at=utcnow() - timedelta(hours=1), error="the last attempt's error")
        )
        session.commit()
    worker = Worker(fast_settings, sessions, KINDS)
    assert worker.claim() == older  # the lower id was created later
    claimed = job(sessions, older)
    assert (claimed.status, claimed.error, claimed.attempts) == (JobStatus.RUNNING, None, 1)
    assert worker.claim() == newer


def test_a_claim_takes_the_highest_priority_first_then_the_oldest(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    with sessions() as session:
        kind = KINDS.get_kind("noop")
        low_old = enqueue(session, kind, {}, priority=-1).id
        plain = enqueue(session, kind, {}).id
        low_new = enqueue(session, kind, {}, priority=-1).id
        high = enqueue(session, kind, {}, priority=5).id
        session.commit()
    assert job(sessions, plain).priority == 0  # the default
    worker = Worker(fast_settings, sessions, KINDS)
    assert [worker.claim() for _ in range(5)] == [high, plain, low_old, low_new, None]


KEPT_CONTEXTS: list[JobContext] = []


def keep_context(context: JobContext, params: NoopParams) -> dict[str, Any]:
    KEPT_CONTEXTS.append(context)
    return {}


def test_a_line_logged_after_its_job_ended_goes_nowhere(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    kinds = with_kind(JobKind("keep_context", NoopParams, keep_context))
    job_id = add_job(sessions, "keep_context", kinds)
    worker = Worker(fast_settings, sessions, kinds)
    assert worker.claim(job_id) == job_id
    assert worker.execute(job_id) == JobStatus.SUCCEEDED
    KEPT_CONTEXTS.pop().log("a thread of the job, still running after it ended")
    assert "still running" not in job(sessions, job_id).log


def test_a_failed_jobs_log_ends_with_its_traceback_and_one_newline(
    sessions: sessionmaker[Session], fast_settings: Settings
) -> None:
    kinds = with_kind(JobKind("explode", ExplodeParams, explode))
    job_id = add_job(sessions, "explode", kinds, message="the reactor melted")
    assert Worker(fast_settings, sessions, kinds).run_once() == JobStatus.FAILED
    log_text = job(sessions, job_id).log
    assert log_text.endswith("ValueError: the reactor melted\n"), log_text[-200:]
