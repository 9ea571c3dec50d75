"""A study belongs to the experimenter who created it, and to the admins: another experimenter
finds it nowhere (not listed; show, open, close, results, exports and the pages answer 404
`no_such_study`, as for a study that does not exist), so a slug tells nothing."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine

from app.models import Role
from app.settings import Settings
from tests.conftest import Account, add_account, log_in
from tests.study_support import add_clips, add_policy, study_body

SLUG = "apple-pilot"


def staff_client(client: Any, account: Account) -> TestClient:
    """A client of `client`'s app logged in as `account`."""
    other = TestClient(client.app)
    log_in(other, account)
    return other


@pytest.fixture
def owner(client: Any, experimenter_user: Account) -> TestClient:
    return staff_client(client, experimenter_user)


@pytest.fixture
def rival(client: Any, migrated_engine: Engine) -> TestClient:
    account = add_account(migrated_engine, "rival@example.org", Role.EXPERIMENTER)
    return staff_client(client, account)


@pytest.fixture
def admin(client: Any, admin_user: Account) -> TestClient:
    return staff_client(client, admin_user)


def not_found(response: Any) -> bool:
    if response.status_code != 404:
        return False
    content_type = response.headers.get("content-type", "")
    return not content_type.startswith("application/json") or (
        response.json()["error"]["code"] == "no_such_study"
    )


def listed(client: TestClient) -> list[str]:
    return [study["slug"] for study in client.get("/api/studies").json()["studies"]]


def test_another_experimenter_gets_404_for_every_call_on_a_study_and_admins_do_not(
    owner: TestClient,
    rival: TestClient,
    admin: TestClient,
    migrated_engine: Engine,
    settings: Settings,
) -> None:
    policy = add_policy(migrated_engine)
    assert owner.post("/api/studies", json=study_body(policy)).status_code == 201
    add_clips(migrated_engine, SLUG, settings)
    theirs = study_body(policy, slug="rival-pilot")
    assert rival.post("/api/studies", json=theirs).status_code == 201
    assert listed(owner) == [SLUG]
    assert listed(rival) == ["rival-pilot"]
    assert sorted(listed(admin)) == [SLUG, "rival-pilot"]
    assert SLUG not in rival.get("/experimenter/studies").text

    def refused_everything() -> None:
        for response in (
            rival.get(f"/api/studies/{SLUG}"),
            rival.post(f"/api/studies/{SLUG}/open"),
            rival.post(f"/api/studies/{SLUG}/close"),
            rival.get(f"/api/studies/{SLUG}/export/labels.csv"),
            rival.get(f"/experimenter/studies/{SLUG}"),
            rival.post(f"/experimenter/studies/{SLUG}/open", follow_redirects=False),
            rival.post(f"/experimenter/studies/{SLUG}/close", follow_redirects=False),
        ):
            assert not_found(response), (response.request.url, response.status_code)

    refused_everything()  # a draft
    assert owner.post(f"/api/studies/{SLUG}/open").json()["status"] == "open"
    refused_everything()  # open
    assert owner.get(f"/api/studies/{SLUG}").json()["status"] == "open"
    assert admin.post(f"/api/studies/{SLUG}/close").json()["status"] == "closed"
    refused_everything()  # closed: results and exports
    assert owner.get(f"/api/studies/{SLUG}/export/labels.csv").status_code == 200
    assert admin.get(f"/api/studies/{SLUG}/export/summary.csv").status_code == 200
    assert "Human" in admin.get(f"/experimenter/studies/{SLUG}").text
    assert "Human" in owner.get(f"/api/studies/{SLUG}").text
