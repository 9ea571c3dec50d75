"""Submitting jobs (validation, dotted parameters, frozen demo selections), running one in this
process as a worker would, the job's log and the progress report shape."""

import re
import threading
from typing import Any

import pytest
from sqlalchemy import Engine, update
from sqlalchemy.orm import Session, sessionmaker

from app.db import make_session_factory
from app.demos import DemoSelection, resolve_demos
from app.jobs.kinds import (
    LOG_LIMIT,
    JobContext,
    JobKind,
    JobParams,
    JobParamsError,
    JobStopped,
    Registry,
)
from app.jobs.progress import ProgressReporter
from app.jobs.submit import (
    NoSuchJob,
    cancel_job,
    job_dict,
    nest_params,
    parse_param,
    run_job_in_process,
    submit_job,
)
from app.jobs.worker import Worker, append_log
from app.models import Episode, EpisodeSource, EpisodeStatus, Job, JobStatus
from app.settings import Settings
from app.tasks import KINDS


class WithDemos(JobParams):
    game: str = "apple"
    demos: DemoSelection = DemoSelection()


@pytest.fixture
def sessions(migrated_engine: Engine) -> sessionmaker[Session]:
    return make_session_factory(migrated_engine)


def add_episode(session: Session, **fields: Any) -> str:
    values: dict[str, Any] = {
        "game": "apple",
        "game_version": "1",
        "source": EpisodeSource.BOT,
        "bot_name": "humanlike",
        "status": EpisodeStatus.COMPLETED,
        **fields,
    }
    episode = Episode(**values)
    session.add(episode)
    session.flush()
    return episode.id


def test_parameters_parse_as_json_else_strings_and_dotted_keys_nest() -> None:
    assert parse_param("alpha=0.5") == ("alpha", 0.5)
    assert parse_param("alphas=[0,0.5,1]") == ("alphas", [0, 0.5, 1])
    assert parse_param("demos.game=apple") == ("demos.game", "apple")
    assert parse_param("name=") == ("name", "")
    with pytest.raises(JobParamsError):
        parse_param("alpha")
    assert nest_params([("demos.source", "human"), ("demos.game", "apple"), ("seed", 3)]) == {
        "demos": {"source": "human", "game": "apple"},
        "seed": 3,
    }
    with pytest.raises(JobParamsError, match="demos"):
        nest_params([("demos", 1), ("demos.game", "apple")])


def test_submit_validates_and_names_the_field(sessions: sessionmaker[Session]) -> None:
    with sessions() as session:
        with pytest.raises(JobParamsError, match="seconds") as caught:
            submit_job(session, KINDS, "sleep", {"seconds": -1})
        assert caught.value.problems[0][0] == "seconds"
        with pytest.raises(JobParamsError, match="unknown job kind"):
            submit_job(session, KINDS, "nothing", {})
        job = submit_job(session, KINDS, "noop", {"echo.a": 1}, parent_id=None)
        session.commit()
        assert (job.status, job.params, job.demo_episode_ids) == (
            JobStatus.QUEUED,
            {"echo": {"a": 1}},
            [],
        )


def test_a_demo_selection_is_frozen_and_an_empty_one_refused(
    sessions: sessionmaker[Session],
) -> None:
    with sessions() as session:
        first = add_episode(session)
        add_episode(session, bot_name="other")
        add_episode(session, flags={"practice": True})
        add_episode(session, status=EpisodeStatus.ABANDONED)
        add_episode(session, source=EpisodeSource.HUMAN, bot_name=None)
        session.commit()
        from app.demos import select_episodes

        picked = select_episodes(
            session, "apple", sources=["bot"], bot_name="humanlike", exclude_practice=True
        )
        assert [episode.id for episode in picked] == [first]
        chosen = WithDemos.model_validate({"demos": {"source": "bot", "bot": "humanlike"}})
        assert resolve_demos(session, chosen) == [first]
        with pytest.raises(JobParamsError, match="demos") as caught:
            resolve_demos(session, WithDemos.model_validate({"demos": {"source": "policy"}}))
        assert caught.value.problems == [("demos", "no recorded episode matches the selection")]
        with pytest.raises(JobParamsError, match="demos.game"):
            resolve_demos(session, WithDemos.model_validate({"demos": {"game": "racer"}}))


def test_run_in_process_logs_reports_and_finishes(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    with sessions() as session:
        job_id = submit_job(session, KINDS, "sleep", {"seconds": 0.2, "step_s": 0.02}).id
        session.commit()
    seen: list[dict[str, Any]] = []
    job = run_job_in_process(settings, KINDS, job_id, seen.append, session_factory=sessions)
    assert job.status == JobStatus.SUCCEEDED
    assert seen and "elapsed_s" in seen[0]
    assert "sleep job, attempt 1" in job.log and job.log.rstrip().endswith("succeeded")
    again = run_job_in_process(settings, KINDS, job_id, session_factory=sessions)
    assert (again.status, again.attempts, again.log) == (JobStatus.SUCCEEDED, 1, job.log)
    with pytest.raises(NoSuchJob, match="no job with id 999"):
        run_job_in_process(settings, KINDS, 999, session_factory=sessions)


def test_a_job_a_worker_claimed_first_is_followed_to_its_end_never_run_twice(
    sessions: sessionmaker[Session], settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("app.jobs.submit.FOLLOW_POLL_S", 0.02)
    with sessions() as session:
        job_id = submit_job(session, KINDS, "noop", {}).id
        session.commit()
    elsewhere = Worker(settings, sessions, KINDS, worker_id="elsewhere")
    assert elsewhere.claim(job_id) == job_id
    progress = {"fraction": 0.5, "phase": "halfway"}
    with sessions() as session:
        session.execute(update(Job).where(Job.id == job_id).values(progress=progress))
        session.commit()
    # Asked to stop while following: the job goes on on its worker, untouched.
    stopped = threading.Event()
    stopped.set()
    seen: list[dict[str, Any]] = []
    left = run_job_in_process(settings, KINDS, job_id, seen.append, session_factory=sessions,
                              stop=stopped)  # fmt: skip
    assert (left.status, left.claimed_by, seen) == (JobStatus.RUNNING, "elsewhere", [progress])

    shown = threading.Event()
    followed: list[Job] = []
    finished: list[Job] = []

    def on_progress(report: dict[str, Any]) -> None:
        seen.append(report)
        shown.set()

    def follow() -> None:
        job = run_job_in_process(
            settings,
            KINDS,
            job_id,
            on_progress,
            session_factory=sessions,
            on_follow=followed.append,
        )
        finished.append(job)

    follower = threading.Thread(target=follow)
    follower.start()
    assert shown.wait(30)  # following it, the stored progress shown
    assert elsewhere.execute(job_id) == JobStatus.SUCCEEDED
    follower.join(30)
    (job,) = finished
    assert (job.status, job.claimed_by, job.attempts) == (JobStatus.SUCCEEDED, "elsewhere", 1)
    assert [row.claimed_by for row in followed] == ["elsewhere"]
    assert job.log.count("noop job, attempt") == 1 and "in-process" not in job.log


def test_a_job_resumed_from_its_checkpoint_says_so_in_its_log(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    from app.tasks.common import checkpoint_of

    stop = threading.Event()

    def resumable(context: JobContext, params: JobParams) -> dict[str, Any]:
        checkpoint = checkpoint_of(context)
        state = checkpoint.load()
        if state is None:  # the first attempt saves and is stopped
            checkpoint.save({"done": 2})
            stop.set()
            raise JobStopped
        return {"resumed_at": state["done"]}

    kinds = Registry((*KINDS.values(), JobKind("resumable", JobParams, resumable)))
    with sessions() as session:
        job_id = submit_job(session, kinds, "resumable", {}).id
        session.commit()
    stopped = run_job_in_process(settings, kinds, job_id, session_factory=sessions, stop=stop)
    assert stopped.status == JobStatus.QUEUED and "resumed" not in stopped.log
    job = run_job_in_process(settings, kinds, job_id, session_factory=sessions)
    assert job.status == JobStatus.SUCCEEDED and job.result == {"resumed_at": 2}
    (line,) = [line for line in job.log.splitlines() if "resumed from its checkpoint" in line]
    assert re.search(rf"job-{job_id}\.ckpt, saved \d{{4}}-\d\d-\d\dT\d\d:\d\d:\d\dZ$", line)


def test_a_raising_job_fails_with_its_traceback_in_the_log(
    sessions: sessionmaker[Session], settings: Settings
) -> None:
    def explode(context: JobContext, params: JobParams) -> dict[str, Any]:
        context.log("about to fail")
        raise RuntimeError("the reactor melted")

    kinds = Registry((*KINDS.values(), JobKind("explode", JobParams, explode)))
    with sessions() as session:
        job_id = submit_job(session, kinds, "explode", {}).id
        session.commit()
    job = run_job_in_process(settings, kinds, job_id, session_factory=sessions)
    assert job.status == JobStatus.FAILED
    assert "about to fail" in job.log
    assert "Traceback" in job.log and "RuntimeError: the reactor melted" in job.log
    assert "the reactor melted" in (job.error or "")
    described = job_dict(job)
    assert described["status"] == "failed" and described["log"] == job.log


def test_cancel_a_queued_job(sessions: sessionmaker[Session]) -> None:
    with sessions() as session:
        job = submit_job(session, KINDS, "noop", {})
        cancel_job(session, job)
        session.commit()
        assert session.get_one(Job, job.id).status == JobStatus.CANCELLED


def test_the_log_keeps_its_tail() -> None:
    text = "".join(f"line {index}\n" for index in range(20_000))
    kept = append_log("", text)
    assert len(kept) <= LOG_LIMIT and kept.startswith("line ") and kept.endswith("line 19999\n")


def test_progress_reports_have_the_documented_shape_and_a_thinned_curve() -> None:
    from agents.training import Progress

    reports: list[dict[str, Any]] = []
    reporter = ProgressReporter(reports.append, max_points=10)
    callback = reporter.stage("teacher", 0.0, 0.5)
    for step in range(1, 101):
        callback(
            Progress(
                done=step * 100,
                total=10_000,
                steps_per_second=50.0,
                point={"env_steps": step * 100, "mean_return": float(step)},
            )
        )
    last = reports[-1]
    assert set(last) == {
        "fraction",
        "phase",
        "done",
        "total",
        "unit",
        "steps_per_second",
        "curve",
    }
    assert (last["fraction"], last["phase"], last["unit"]) == (0.5, "teacher", "env_steps")
    curve = last["curve"]
    assert len(curve) <= 11 and curve[-1]["env_steps"] == 10_000
    steps = [point["env_steps"] for point in curve[:-1]]
    gaps = {b - a for a, b in zip(steps, steps[1:], strict=False)}
    assert len(gaps) == 1, f"unevenly thinned: {steps}"
    reporter.update(phase="evaluation", done=3, total=10, unit="episodes", fraction=0.6)
    assert reports[-1]["phase"] == "evaluation" and reports[-1]["steps_per_second"] is None
