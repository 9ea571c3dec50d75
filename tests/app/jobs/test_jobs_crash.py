"""The queue under crashes and at scale, with real `humanlike worker` processes: four workers on
PostgreSQL share forty jobs and run each exactly once; a worker SIGKILLed mid-training loses its
job when its lease expires, and another worker resumes it from its checkpoint to the very policy
an uninterrupted run of the same seed makes; a job whose code raises ends failed with its
traceback while the worker serves the next one; a stopped `record_demos` records only the
episodes it had not."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from app.db import make_session_factory
from app.jobs.queue import enqueue
from app.jobs.submit import run_job_in_process, submit_job
from app.models import Episode, Job, JobStatus, Policy
from app.settings import Settings
from app.tasks import KINDS
from tests.artifact_support import is_stored, stored_path
from tests.conftest import PROJECT_ROOT

WAIT_S = 90.0


@pytest.fixture
def sessions(migrated_engine: Engine) -> sessionmaker[Session]:
    return make_session_factory(migrated_engine)


def wait_for(condition: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"gave up after {timeout} s waiting for {what}")
        time.sleep(0.05)


def jobs(sessions: sessionmaker[Session], ids: list[int]) -> list[Job]:
    with sessions() as session:
        return list(session.scalars(select(Job).where(Job.id.in_(ids)).order_by(Job.id)))


def one(sessions: sessionmaker[Session], job_id: int) -> Job:
    return jobs(sessions, [job_id])[0]


class Workers:
    """`humanlike worker` processes on the test's database, killed at the end if still alive."""

    def __init__(self, settings: Settings, tmp_path: Path) -> None:
        self.settings = settings
        self.tmp_path = tmp_path
        self.processes: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, **env: str) -> subprocess.Popen[bytes]:
        environment = {
            **{k: v for k, v in os.environ.items() if not k.startswith("HUMANLIKE_")},
            "HUMANLIKE_DATABASE_URL": self.settings.database_url,
            "HUMANLIKE_DATA_DIR": str(self.settings.data_dir),
            "HUMANLIKE_DEVICE": "cpu",
            "HUMANLIKE_WORKER_POLL_S": "0.05",
            "HUMANLIKE_WORKER_HEARTBEAT_S": "0.1",
            **env,
        }
        log = (self.tmp_path / f"{name}.log").open("wb")
        process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "worker", "--id", name],
            cwd=PROJECT_ROOT,
            env=environment,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        self.processes.append(process)
        return process

    def stop_all(self) -> None:
        for process in self.processes:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in self.processes:
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


@pytest.fixture
def workers(settings: Settings, tmp_path: Path) -> Iterator[Workers]:
    pool = Workers(settings, tmp_path)
    yield pool
    pool.stop_all()


@pytest.mark.parametrize("db_url", ["postgresql"], indirect=True)
def test_four_worker_processes_run_forty_jobs_each_exactly_once(
    sessions: sessionmaker[Session], workers: Workers
) -> None:
    with sessions() as session:
        ids = [
            enqueue(session, KINDS["sleep"], {"seconds": 0.05, "step_s": 0.01}).id
            if index % 2
            else enqueue(session, KINDS["noop"], {"echo": index}).id
            for index in range(40)
        ]
        session.commit()
    for index in range(4):
        workers.start(f"worker-{index}")
    wait_for(
        lambda: all(job.status == JobStatus.SUCCEEDED for job in jobs(sessions, ids)),
        "the 40 jobs to succeed",
    )
    done = jobs(sessions, ids)
    assert [job.attempts for job in done] == [1] * 40
    for job in done:
        assert job.log.count(" job, attempt ") == 1, job.log  # claimed once, run once
        assert job.log.count("succeeded") == 1
    assert [job.result for job in done[::2]] == [{"echo": index} for index in range(0, 40, 2)]
    assert len({job.claimed_by for job in done}) >= 2  # the workers shared the queue
    workers.stop_all()
    assert [process.returncode for process in workers.processes] == [0] * 4


def student_params() -> dict[str, Any]:
    return {
        "game": "apple",
        "demos.source": "bot",
        "epochs": 12,
        "learning_rate": 1e-3,
        "hidden_sizes": [64, 64],
        "timing_episodes": 0,
    }


def state_dict(settings: Settings, sessions: sessionmaker[Session], job: Job) -> Any:
    with sessions() as session:
        path = stored_path(settings, session.get_one(Policy, job.result["policy"]).path)
    return torch.load(path, weights_only=True)["state_dict"]


@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_a_sigkilled_training_resumes_on_another_worker_to_the_same_policy(
    settings: Settings, sessions: sessionmaker[Session], workers: Workers
) -> None:
    local = settings.model_copy(update={"device": "cpu"})
    with sessions() as session:
        recording = submit_job(
            session, KINDS, "record_demos", {"bot": "humanlike", "episodes": 2}
        ).id
        session.commit()
    assert run_job_in_process(local, KINDS, recording, session_factory=sessions).status == (
        JobStatus.SUCCEEDED
    )
    with sessions() as session:
        crashed = submit_job(session, KINDS, "train_student", student_params()).id
        session.commit()
    checkpoint = f"checkpoints/job-{crashed}.ckpt"

    first = workers.start("doomed", HUMANLIKE_CHECKPOINT_EVERY_S="0")
    wait_for(
        lambda: (
            one(sessions, crashed).progress.get("done", 0) >= 3 and is_stored(settings, checkpoint)
        ),
        "a few epochs and a checkpoint",
    )
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=20)
    killed = one(sessions, crashed)
    assert (killed.status, killed.claimed_by, killed.attempts) == (JobStatus.RUNNING, "doomed", 1)
    assert killed.progress["done"] < 12, "the job ended before the kill; give it more epochs"

    workers.start("survivor", HUMANLIKE_CHECKPOINT_EVERY_S="0", HUMANLIKE_WORKER_STALE_S="1")
    wait_for(lambda: one(sessions, crashed).status == JobStatus.SUCCEEDED, "the resumed job")
    resumed = one(sessions, crashed)
    assert (resumed.attempts, resumed.claimed_by) == (2, "survivor")
    assert "attempt 1, on worker doomed" in resumed.log
    assert "attempt 2, on worker survivor" in resumed.log
    assert not is_stored(settings, checkpoint)
    workers.stop_all()  # the uninterrupted run below is this process's alone

    with sessions() as session:
        whole = submit_job(session, KINDS, "train_student", student_params()).id
        session.commit()
    uninterrupted = run_job_in_process(local, KINDS, whole, session_factory=sessions)
    assert uninterrupted.status == JobStatus.SUCCEEDED
    a, b = state_dict(settings, sessions, resumed), state_dict(settings, sessions, uninterrupted)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[name], b[name]) for name in a)
    # A resume, not a seeded restart to the same end: the survivor's curve (its own reports)
    # holds only the epochs after those the doomed worker had checkpointed.
    survived = [point["epoch"] for point in resumed.progress["curve"]]
    whole_run = [point["epoch"] for point in uninterrupted.progress["curve"]]
    assert len(whole_run) == 12 and 12 - len(survived) >= 2
    assert survived == whole_run[12 - len(survived) :]
    assert f"resumed from its checkpoint job-{crashed}.ckpt" in resumed.log


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_a_job_that_raises_fails_with_its_traceback_and_the_worker_serves_the_next(
    sessions: sessionmaker[Session], workers: Workers
) -> None:
    with sessions() as session:
        row = Policy(name="gone", game="apple", algorithm="dqn", path="policies/gone.pt")
        session.add(row)
        session.flush()
        broken = submit_job(session, KINDS, "evaluate", {"policy": row.id, "episodes": 1}).id
        after = submit_job(session, KINDS, "noop", {"echo": "next"}).id
        session.commit()
    process = workers.start("steady")
    wait_for(lambda: one(sessions, after).status == JobStatus.SUCCEEDED, "the next job")
    failed = one(sessions, broken)
    assert failed.status == JobStatus.FAILED and failed.attempts == 1
    assert "Traceback (most recent call last)" in (failed.error or "")
    assert "Traceback (most recent call last)" in failed.log and "gone.pt" in failed.log
    assert one(sessions, after).result == {"echo": "next"}
    assert process.poll() is None  # still serving


@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_a_stopped_recording_resumes_without_recording_twice(
    settings: Settings, sessions: sessionmaker[Session]
) -> None:
    with sessions() as session:
        job_id = submit_job(
            session, KINDS, "record_demos", {"bot": "humanlike", "episodes": 4, "seed": 7}
        ).id
        session.commit()
    stop = threading.Event()

    def stop_after_two(report: dict[str, Any]) -> None:
        if report.get("done", 0) >= 2:
            stop.set()

    stopped = run_job_in_process(
        settings, KINDS, job_id, stop_after_two, session_factory=sessions, stop=stop
    )
    assert stopped.status == JobStatus.QUEUED
    with sessions() as session:
        before = {row.seed: row.id for row in session.scalars(select(Episode))}
    assert sorted(before) == [7, 8]

    done = run_job_in_process(settings, KINDS, job_id, session_factory=sessions)
    assert done.status == JobStatus.SUCCEEDED, done.error
    result = done.result
    assert result["episodes"] == 4 and result["seeds"] == [7, 8, 9, 10]
    assert result["episode_ids"][:2] == [before[7], before[8]]
    with sessions() as session:
        rows = list(session.scalars(select(Episode).order_by(Episode.seed)))
    assert [row.seed for row in rows] == [7, 8, 9, 10]  # none recorded twice
    assert [row.id for row in rows] == result["episode_ids"]
    assert all(row.flags["job"] == job_id for row in rows)
    assert "resuming: 2 episodes were recorded by an earlier attempt" in done.log
