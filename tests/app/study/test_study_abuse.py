"""Abuse of a study's participant routes, in-process: a flood of joins from one address (429
`rate_limited`), anonymous joins squatting the places of a study with a target (only
participants who answered take a place), and a Prolific or MTurk id taking over someone's
assignment (refused without the attempt's SESSION_ID or assignmentId; a resume elsewhere ends
the first device's token with `resumed_elsewhere`, never silently, and is audit-logged)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import AuditLog
from app.settings import load_settings
from app.web.main import create_app
from tests.app.study.test_study_participant import SLUG, join, open_study
from tests.conftest import TEST_SECRET_KEY, Account, log_in


@pytest.fixture
def make_staff(
    migrated_engine: Engine, db_url: str, tmp_path: Path, experimenter_user: Account
) -> Iterator[Any]:
    """`make(**settings)`: an app with these settings, an experimenter logged in on it and
    the default study open."""
    clients: list[TestClient] = []

    def make(**overrides: Any) -> TestClient:
        settings = load_settings(
            data_dir=tmp_path / "data", database_url=db_url, secret_key=TEST_SECRET_KEY,
            **overrides,
        )  # fmt: skip
        staff = TestClient(create_app(settings))
        staff.__enter__()
        clients.append(staff)
        log_in(staff, experimenter_user)
        return staff

    yield make
    for client in clients:
        client.__exit__(None, None, None)


def newcomer(staff: TestClient) -> TestClient:
    """A participant's client of the same app (from the same address as every test client)."""
    return TestClient(staff.app)


def test_joins_from_one_address_are_limited_429_with_retry_after(
    make_staff: Any, migrated_engine: Engine
) -> None:
    staff = make_staff(joins_per_window=3)
    open_study(staff, migrated_engine, staff.app.state.settings)
    assert [join(newcomer(staff)).status_code for _ in range(3)] == [201, 201, 201]
    refused = join(newcomer(staff))
    assert refused.status_code == 429, refused.text
    assert refused.json()["error"]["code"] == "rate_limited"
    assert 1 <= int(refused.headers["retry-after"]) <= 60


def test_participants_who_never_answered_hold_no_place_in_a_study(
    make_staff: Any, migrated_engine: Engine
) -> None:
    staff = make_staff()
    open_study(staff, migrated_engine, staff.app.state.settings, target_participants=2)
    squatters = [join(newcomer(staff)) for _ in range(3)]
    assert [joined.status_code for joined in squatters] == [201, 201, 201]
    for _ in range(2):
        person = newcomer(staff)
        item = join(person).json()["assignment"]["items"][0]["item"]
        answered = person.post(f"/api/s/{SLUG}/answers", json={"item": item, "answer": "human"})
        assert answered.status_code == 201, answered.text
    full = join(newcomer(staff))
    assert full.status_code == 409 and full.json()["error"]["code"] == "study_full"
    assert staff.get(f"/api/studies/{SLUG}").json()["counts"]["participants"] == 5


def audit_log(engine: Engine) -> list[tuple[str, str | None, dict[str, Any]]]:
    with make_session_factory(engine)() as session:
        rows = session.execute(select(AuditLog.action, AuditLog.target, AuditLog.detail))
        return [(action, target, detail) for action, target, detail in rows]


def bearer(staff: TestClient, token: str) -> TestClient:
    return TestClient(staff.app, headers={"Authorization": f"Bearer {token}"})


@pytest.mark.parametrize(
    ("recruit", "attempt"),
    [
        ({"prolific_pid": "P1", "study_id": "S1"}, {"session_id": "SESSION-1"}),
        ({"worker_id": "W1", "hit_id": "H1"}, {"assignment_id": "ASSIGNMENT-1"}),
    ],
)
def test_a_recruiting_id_alone_does_not_take_over_an_assignment(
    make_staff: Any, migrated_engine: Engine, recruit: dict[str, str], attempt: dict[str, str]
) -> None:
    staff = make_staff()
    open_study(staff, migrated_engine, staff.app.state.settings)
    first = join(newcomer(staff), **recruit, **attempt)
    assert first.status_code == 201
    victim = bearer(staff, first.json()["token"])
    mine = first.json()["assignment"]["assignment"]
    guesses = [{}, {key: "a guess" for key in attempt}]
    for guess in guesses:
        refused = join(newcomer(staff), **recruit, **guess)
        assert refused.status_code == 409, refused.text
        assert refused.json()["error"]["code"] == "resume_refused"
    assert victim.get(f"/api/s/{SLUG}/assignment").json()["assignment"] == mine
    assert not [entry for entry in audit_log(migrated_engine) if entry[0] == "participant.resume"]
    # The same person on another device, with the attempt's id from the recruiter's link.
    resumed = join(newcomer(staff), **recruit, **attempt)
    assert resumed.status_code == 200, resumed.text
    assert resumed.json()["assignment"]["assignment"] == mine
    other_device = bearer(staff, resumed.json()["token"])
    assert other_device.get(f"/api/s/{SLUG}/assignment").json()["assignment"] == mine
    # The first device's token has ended, and it is told so rather than left to guess.
    for told in (
        victim.get(f"/api/s/{SLUG}/assignment"),
        victim.post(f"/api/s/{SLUG}/answers", json={"item": "x", "answer": "human"}),
    ):
        assert told.status_code == 409, told.text
        assert told.json()["error"]["code"] == "resumed_elsewhere"
    ((action, target, detail),) = [
        entry for entry in audit_log(migrated_engine) if entry[0] == "participant.resume"
    ]
    assert target == SLUG and detail["by"] == next(iter(attempt))
    assert detail["participant"] > 0 and detail["assignment"] > 0


def test_a_resume_code_takes_an_assignment_to_another_device_and_nothing_else_does(
    make_staff: Any, migrated_engine: Engine
) -> None:
    """A participant whose link has no attempt id (here none at all, or a Prolific id alone)
    goes on from another device with the resume code their assignment shows: typed in any
    case, without dashes, with O for 0. A wrong code, another study's code or another
    assignment's is refused `resume_refused`; the first device is told `resumed_elsewhere`;
    the resume is audit-logged; a completed assignment's code is `already_completed`."""
    staff = make_staff()
    settings = staff.app.state.settings
    open_study(staff, migrated_engine, settings)
    open_study(staff, migrated_engine, settings, slug="other-study")
    first = join(newcomer(staff))
    assert first.status_code == 201, first.text
    victim = bearer(staff, first.json()["token"])
    mine = first.json()["assignment"]
    code = mine["resume_code"]
    assert len(code) == 14 and code.count("-") == 2, code
    assert victim.get(f"/api/s/{SLUG}/assignment").json()["resume_code"] == code
    recruit = join(newcomer(staff), prolific_pid="P-ALONE").json()["assignment"]
    elsewhere = join(newcomer(staff), "other-study").json()["assignment"]["resume_code"]
    first_wrong = ("0" if code[0] != "0" else "1") + code[1:]
    last_wrong = code[:-1] + ("0" if code[-1] != "0" else "1")
    for guess in (first_wrong, last_wrong, code + "0", elsewhere, "", " "):
        refused = join(newcomer(staff), resume_code=guess)
        if guess.strip():
            assert refused.status_code == 409, (guess, refused.text)
            assert refused.json()["error"]["code"] == "resume_refused", guess
        else:  # no code: a newcomer, as before
            assert refused.status_code == 201, refused.text
            assert refused.json()["assignment"]["assignment"] != mine["assignment"]
    assert victim.get(f"/api/s/{SLUG}/assignment").status_code == 200
    assert not [entry for entry in audit_log(migrated_engine) if entry[0] == "participant.resume"]

    typed = code.lower().replace("-", "").replace("0", "o")
    resumed = join(newcomer(staff), resume_code=typed)
    assert resumed.status_code == 200, resumed.text
    assert resumed.json()["assignment"]["assignment"] == mine["assignment"]
    other_device = bearer(staff, resumed.json()["token"])
    items = other_device.get(f"/api/s/{SLUG}/assignment").json()["items"]
    told = victim.get(f"/api/s/{SLUG}/assignment")
    assert told.status_code == 409 and told.json()["error"]["code"] == "resumed_elsewhere"
    ((_, target, detail),) = [
        entry for entry in audit_log(migrated_engine) if entry[0] == "participant.resume"
    ]
    assert target == SLUG and detail["by"] == "resume_code"
    # The recruit with a Prolific id alone resumes by their code too (their id alone would not).
    assert join(newcomer(staff), prolific_pid="P-ALONE").status_code == 409
    again = join(newcomer(staff), prolific_pid="P-ALONE", resume_code=recruit["resume_code"])
    assert (
        again.status_code == 200
        and again.json()["assignment"]["assignment"] == (recruit["assignment"])
    )
    for item in items:
        answer = {"item": item["item"], "answer": "human"}
        assert other_device.post(f"/api/s/{SLUG}/answers", json=answer).status_code == 201
    done = join(newcomer(staff), resume_code=code)
    assert done.status_code == 409 and done.json()["error"]["code"] == "already_completed"
