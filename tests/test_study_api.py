"""Studies on the experimenter side: create, open, close, list, show, exports (API and CLI)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import AuditLog, Job
from app.settings import Settings
from app.study.exports import (
    BEHAVIOUR_SOURCE_COLUMNS,
    LABEL_COLUMNS,
    PARTICIPANT_COLUMNS,
    SUMMARY_COLUMNS,
)
from app.study.judging import BEHAVIOUR_COLUMNS
from tests.study_support import add_clips, add_policy, human_episode, study_body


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
    add_clips(migrated_engine, "apple-pilot", settings.artifacts_dir)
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
    add_clips(migrated_engine, "cli-study", settings.artifacts_dir)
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


def test_the_command_line_offers_every_study_export() -> None:
    from app.study.commands import STUDY_EXPORTS
    from app.study.exports import EXPORTS

    assert STUDY_EXPORTS == EXPORTS
