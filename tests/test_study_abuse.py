"""Abuse of a study's participant routes, in-process: a flood of joins from one address (429
`rate_limited`), anonymous joins squatting the places of a study with a target (only
participants who answered take a place)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine

from app.settings import load_settings
from app.web.main import create_app
from tests.conftest import TEST_SECRET_KEY, Account, log_in
from tests.test_study_participant import SLUG, join, open_study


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
