"""Studies on the experimenter side: create, open, close, list, show, exports (API and CLI)."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import threading
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, event, select
from sqlalchemy.orm import Session

from app.cli_support import say_following
from app.db import make_session_factory
from app.jobs.kinds import JobContext, Registry
from app.jobs.worker import Worker
from app.models import (
    AuditLog,
    Clip,
    Episode,
    EpisodeSource,
    EpisodeStatus,
    Job,
    JobStatus,
    Study,
)
from app.settings import Settings
from app.study.exports import (
    BEHAVIOUR_SOURCE_COLUMNS,
    LABEL_COLUMNS,
    PARTICIPANT_COLUMNS,
    SUMMARY_COLUMNS,
)
from app.study.judging import BEHAVIOUR_COLUMNS
from app.study.opening import OPENING_PRIORITY
from app.tasks import KINDS
from tests.study_support import FAKE_MP4, add_clips, add_policy, human_episode, study_body


@pytest.fixture
def staff(client: Any, experimenter_user: Any, login: Any) -> Any:
    login(client, experimenter_user)
    return client


def audit_actions(engine: Engine) -> list[str]:
    with make_session_factory(engine)() as session:
        return list(session.scalars(select(AuditLog.action).order_by(AuditLog.id)))


def test_create_list_show_and_refusals(staff: Any, migrated_engine: Engine) -> None:
    policy = add_policy(migrated_engine)
    response = staff.post("/api/studies", json=study_body(policy))
    assert response.status_code == 201, response.text
    assert response.json() == {"slug": "apple-pilot", "status": "draft"}
    again = staff.post("/api/studies", json=study_body(policy))
    assert again.status_code == 409 and again.json()["error"]["code"] == "slug_taken"
    listing = staff.get("/api/studies").json()["studies"]
    assert [study["slug"] for study in listing] == ["apple-pilot"]
    shown = staff.get("/api/studies/apple-pilot").json()
    assert shown["status"] == "draft"
    assert [source["label"] for source in shown["sources"]] == ["Human", "DQN", "Scripted"]
    assert shown["completion_url"] == "https://app.prolific.com/submissions/complete?cc=C0DE42"
    assert staff.get("/api/studies/nope").json()["error"]["code"] == "no_such_study"


@pytest.mark.parametrize(
    ("change", "loc"),
    [
        ({"slug": "Bad Slug"}, "slug"),
        ({"game": "chess"}, "game"),
        ({"design": "triple"}, "design"),
        ({"sources": []}, "sources"),
        ({"completion_url": "javascript:alert(1)"}, "completion_url"),
    ],
)
def test_a_bad_study_is_a_422_naming_the_field(
    staff: Any, migrated_engine: Engine, change: dict[str, Any], loc: str
) -> None:
    response = staff.post("/api/studies", json=study_body(1, **change))
    assert response.status_code == 422
    assert loc in json.dumps(response.json()["error"]["details"])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"slug": "Bad Slug"}, "The slug may hold only lower-case letters (a-z), digits and "
         "hyphens, starting with a letter or a digit, at most 63 characters (e.g. apple-pilot)."),
        ({"game": "chess"}, "There is no game called “chess”. The games are apple, gopher and "
         "racer."),
        ({"sources": [{"label": "DQN", "kind": "policy"}]},
         "A policy source needs `policy`, the id of a trained policy."),
    ],
)  # fmt: skip
def test_a_bad_studys_problems_are_sentences_a_person_understands(
    staff: Any, migrated_engine: Engine, change: dict[str, Any], message: str
) -> None:
    details = staff.post("/api/studies", json=study_body(1, **change)).json()["error"]["details"]
    assert [detail["msg"] for detail in details] == [message]


def test_unknown_policy_and_bot_are_refused(staff: Any, migrated_engine: Engine) -> None:
    body = study_body(99)
    response = staff.post("/api/studies", json=body)
    assert response.status_code == 422
    assert response.json()["error"]["details"][0]["loc"] == ["body", "sources", "1", "policy"]
    policy = add_policy(migrated_engine)
    body = study_body(policy)
    body["sources"][2]["bot"] = "nobody"
    response = staff.post("/api/studies", json=body)
    assert response.status_code == 422 and "bot" in response.text


def test_participants_and_anonymous_cannot_use_the_experimenter_api(client: Any) -> None:
    assert client.post("/api/studies", json={}).status_code == 401
    assert client.get("/api/studies").status_code == 401


def test_open_records_bots_and_policies_before_rendering(
    staff: Any, migrated_engine: Engine
) -> None:
    policy = add_policy(migrated_engine)
    human_episode(migrated_engine)
    staff.post("/api/studies", json=study_body(policy))
    step = staff.post("/api/studies/apple-pilot/open")
    assert step.status_code == 202, step.text
    assert step.json()["status"] == "recording"
    with make_session_factory(migrated_engine)() as session:
        jobs = session.scalars(select(Job).order_by(Job.id)).all()
        assert [job.kind for job in jobs] == ["record_demos", "record_demos"]
        assert {job.params.get("bot") or job.params.get("policy") for job in jobs} == {
            "optimal",
            policy,
        }
    shown = staff.get("/api/studies/apple-pilot").json()
    assert shown["status"] == "draft" and len(shown["opening"]["jobs"]) == 2


def test_open_close_and_export_lifecycle(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    policy = add_policy(migrated_engine)
    staff.post("/api/studies", json=study_body(policy))
    add_clips(migrated_engine, "apple-pilot", settings)
    opened = staff.post("/api/studies/apple-pilot/open")
    assert opened.status_code == 200 and opened.json()["status"] == "open"
    shown = staff.get("/api/studies/apple-pilot").json()
    assert shown["status"] == "open"
    assert "sources" not in shown and "DQN" not in json.dumps(shown)
    assert shown["counts"] == {"participants": 0, "completed": 0, "answers": 0}
    refused = staff.get("/api/studies/apple-pilot/export/labels.csv")
    assert refused.status_code == 409 and refused.json()["error"]["code"] == "study_open"
    assert staff.post("/api/studies/apple-pilot/close").json()["status"] == "closed"
    shown = staff.get("/api/studies/apple-pilot").json()
    assert [source["clips"] for source in shown["sources"]] == [2, 2, 2]
    for name, columns in [
        ("labels", LABEL_COLUMNS),
        ("summary", SUMMARY_COLUMNS),
        ("participants", PARTICIPANT_COLUMNS),
    ]:
        response = staff.get(f"/api/studies/apple-pilot/export/{name}.csv")
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/csv")
        header = next(csv.reader(io.StringIO(response.text)))
        assert header == columns
    actions = audit_actions(migrated_engine)
    assert actions.count("export") == 3
    assert "unblind" in actions and "study.open" in actions and "study.close" in actions


def test_the_command_line_mirrors_the_api(
    migrated_engine: Engine, settings: Settings, tmp_path: Path, monkeypatch: Any, capsys: Any
) -> None:
    from app.cli import main

    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", settings.database_url)
    monkeypatch.setenv("HUMANLIKE_DATA_DIR", str(settings.data_dir))
    policy = add_policy(migrated_engine)
    spec = tmp_path / "study.json"
    spec.write_text(json.dumps(study_body(policy, slug="cli-study")))
    assert main(["studies", "create", "--file", str(spec)]) == 0
    assert json.loads(capsys.readouterr().out.strip()) == {"slug": "cli-study", "status": "draft"}
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(study_body(policy, slug="Bad")))
    assert main(["studies", "create", "--file", str(bad)]) == 2
    assert "slug" in capsys.readouterr().err
    add_clips(migrated_engine, "cli-study", settings)
    assert main(["studies", "open", "cli-study"]) == 0
    assert json.loads(capsys.readouterr().out.strip())["status"] == "open"
    assert main(["studies", "list"]) == 0
    assert "cli-study" in capsys.readouterr().out
    out = tmp_path / "labels.csv"
    assert main(["export", "labels", "--study", "cli-study", "--out", str(out)]) == 1
    assert "study_open" in capsys.readouterr().err
    assert main(["studies", "show", "cli-study"]) == 0
    assert "Scripted" not in capsys.readouterr().out
    assert main(["studies", "close", "cli-study"]) == 0
    capsys.readouterr()
    assert main(["export", "summary", "--study", "cli-study", "--out", str(out)]) == 0
    assert out.read_text().splitlines()[0].split(",") == SUMMARY_COLUMNS
    assert main(["export", "behaviour", "--study", "cli-study", "--out", str(out)]) == 0
    assert out.read_text().splitlines() == [
        ",".join([*BEHAVIOUR_SOURCE_COLUMNS, *BEHAVIOUR_COLUMNS])
    ]


def test_opening_queues_no_more_clips_than_the_cap_and_below_jobs_submitted_by_hand(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    from app.jobs.submit import submit_job

    policy = add_policy(migrated_engine)
    human_episode(migrated_engine)
    staff.post("/api/studies", json=study_body(policy))  # 3 sources × 2 clips
    settings.study_open_max_clips = 5
    refused = staff.post("/api/studies/apple-pilot/open")
    assert refused.status_code == 409, refused.text
    error = refused.json()["error"]
    assert error["code"] == "too_many_clips"
    assert (
        "6 clips" in error["message"] and "HUMANLIKE_STUDY_OPEN_MAX_CLIPS (5)" in error["message"]
    )
    sessions = make_session_factory(migrated_engine)
    with sessions() as session:
        assert session.scalars(select(Job)).all() == []  # nothing queued
    settings.study_open_max_clips = 6
    assert staff.post("/api/studies/apple-pilot/open").status_code == 202
    with sessions() as session:
        opening = session.scalars(select(Job).order_by(Job.id)).all()
        by_hand = submit_job(session, KINDS, "noop", {}).id  # an admin's, queued after them
        session.commit()
    assert [job.kind for job in opening] == ["record_demos", "record_demos"]
    assert {job.priority for job in opening} == {OPENING_PRIORITY} and OPENING_PRIORITY < 0
    worker = Worker(settings, sessions, KINDS)
    assert worker.claim() == by_hand
    assert [worker.claim(), worker.claim()] == [job.id for job in opening]


def quick_opening_kinds(fail_record: bool = False) -> Registry:
    """`KINDS` with record_demos and render_clips standing in for the real ones (same names and
    parameters): rows for the recorded episodes, clip rows with a small file each."""

    def record(context: JobContext, params: Any) -> dict[str, Any]:
        if fail_record:
            raise RuntimeError("the recorder broke")
        with context.session_factory() as session:
            source = EpisodeSource.BOT if params.bot else EpisodeSource.POLICY
            episodes = [Episode(game=params.game, game_version="1", source=source, seed=number,
                                bot_name=params.bot, policy_id=params.policy,
                                status=EpisodeStatus.COMPLETED, steps=450)
                        for number in range(params.episodes)]  # fmt: skip
            session.add_all(episodes)
            session.commit()
            return {"episode_ids": [episode.id for episode in episodes]}

    def render(context: JobContext, params: Any) -> dict[str, Any]:
        with context.session_factory() as session:
            study = session.get_one(Study, params.study)
            for source in study.sources:
                for number in range(study.clips_per_source):
                    episode_id = source.episode_ids[number % len(source.episode_ids)]
                    token = f"clip-{source.id}-{number}"
                    context.artifacts.put_stream(f"clips/{token}.mp4", io.BytesIO(FAKE_MP4))
                    session.add(Clip(token=token, study_id=study.id, source_id=source.id,
                                     episode_id=episode_id, frames=450,
                                     path=f"clips/{token}.mp4"))  # fmt: skip
            session.commit()
        return {"clips": study.clips_per_source * len(study.sources)}

    quick = {"record_demos": record, "render_clips": render}
    return Registry(
        dataclasses.replace(kind, run=quick[name]) if name in quick else kind
        for name, kind in KINDS.items()
    )


@pytest.mark.parametrize("fails", [False, True], ids=["succeeds", "fails"])
def test_studies_open_follows_a_job_a_worker_claimed_first_instead_of_racing_it(
    migrated_engine: Engine, settings: Settings, monkeypatch: Any, capsys: Any, fails: bool
) -> None:
    """A worker claims a recording job between the moment `studies open` queues it and the
    moment the command would claim it (as `humanlike run`'s worker does): the command runs the
    other job itself, follows the worker's to its end, renders and opens, exit 0; or, when the
    worker's job fails, says `open_failed` and exits 1, as for a job run here."""
    from app.cli import main

    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", settings.database_url)
    monkeypatch.setenv("HUMANLIKE_DATA_DIR", str(settings.data_dir))
    kinds = quick_opening_kinds(fail_record=fails)
    monkeypatch.setattr("app.study.commands.KINDS", kinds)
    monkeypatch.setattr("app.jobs.submit.FOLLOW_POLL_S", 0.02)
    human_episode(migrated_engine)
    spec = settings.data_dir / "study.json"
    spec.parent.mkdir(parents=True, exist_ok=True)
    spec.write_text(json.dumps(study_body(add_policy(migrated_engine))))
    assert main(["studies", "create", "--file", str(spec)]) == 0
    sessions = make_session_factory(migrated_engine)
    elsewhere = Worker(settings, sessions, kinds, worker_id="elsewhere")
    claimed: list[int] = []
    runs: list[threading.Thread] = []
    # The other worker runs its claimed job once the command follows it: were it done first,
    # the command would find it finished and have nothing to follow.
    followed_now = threading.Event()

    def say_and_release(job: Job) -> None:
        say_following(job)
        followed_now.set()

    monkeypatch.setattr("app.study.commands.say_following", say_and_release)

    def run_once_followed(job_id: int) -> None:
        followed_now.wait(30)
        elsewhere.execute(job_id)

    def claim_the_first_queued_recording(_session: Session) -> None:
        if claimed:
            return
        with sessions() as session:
            job_id = session.scalar(select(Job.id).where(Job.kind == "record_demos",
                                    Job.status == JobStatus.QUEUED).order_by(Job.id))  # fmt: skip
        if job_id is None:
            return
        claimed.append(job_id)
        assert elsewhere.claim(job_id) == job_id
        runs.append(threading.Thread(target=run_once_followed, args=(job_id,)))
        runs[0].start()

    event.listen(Session, "after_commit", claim_the_first_queued_recording)
    try:
        status = main(["studies", "open", "apple-pilot", "--no-progress"])
    finally:
        event.remove(Session, "after_commit", claim_the_first_queued_recording)
        for run in runs:
            run.join(30)
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert f"job {claimed[0]} runs on worker elsewhere: following it" in captured.err
    with sessions() as session:
        jobs = {job.id: job for job in session.scalars(select(Job))}
        study = session.scalars(select(Study)).one()
    followed = jobs[claimed[0]]
    assert (followed.claimed_by, followed.attempts) == ("elsewhere", 1)
    others = [job for job in jobs.values() if job.id != claimed[0]]
    if fails:
        assert status == 1
        assert f"open_failed: job {claimed[0]} failed" in captured.err
        assert followed.status == JobStatus.FAILED and study.status.value == "draft"
        return
    assert status == 0, captured.err
    assert json.loads(captured.out.strip().splitlines()[-1]) == {
        "slug": "apple-pilot", "status": "open"}  # fmt: skip
    assert followed.status == JobStatus.SUCCEEDED
    assert sorted(job.kind for job in others) == ["record_demos", "render_clips"]
    assert all(job.status == JobStatus.SUCCEEDED and job.claimed_by != "elsewhere"
               and job.attempts == 1 for job in others)  # fmt: skip


def test_the_command_line_offers_every_study_export() -> None:
    from app.study.commands import STUDY_EXPORTS
    from app.study.exports import EXPORTS

    assert STUDY_EXPORTS == EXPORTS
