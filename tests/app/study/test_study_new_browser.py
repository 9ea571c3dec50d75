"""The new-study form in a real browser (Debian's Chromium through Playwright, a uvicorn process
on SQLite): an experimenter starts from the Apple template, fills the policy ids and a slug, sees
a bad slug's problem next to the slug, submits, lands on the study's page, and the study is a
draft; opened once, the page follows the opening by itself. `wait_for_function` predicates are
functions (the pages' CSP forbids evaluating strings).
"""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import select

from app.db import make_session_factory
from app.models import Job, JobStatus, Role
from tests.conftest import LiveServer, add_account
from tests.study_support import add_policy, human_episode

pytestmark = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
TIMEOUT_MS = 30_000


def set_first_job(
    live_server: LiveServer, status: JobStatus, progress: dict[str, Any], error: str | None = None
) -> None:
    """Move the first queued job on as a worker would (the live server runs none)."""
    engine = live_server.engine()
    try:
        with make_session_factory(engine)() as session:
            job = session.scalars(select(Job).order_by(Job.id)).first()
            assert job is not None
            job.status, job.progress, job.error = status, progress, error
            session.commit()
    finally:
        engine.dispose()


def test_an_experimenter_builds_a_study_from_the_apple_template(
    live_server: LiveServer, page: Any
) -> None:
    engine = live_server.engine()
    try:
        account = add_account(engine, "experimenter@example.org", Role.EXPERIMENTER)
        policy_id = add_policy(engine)
        human_episode(engine)
    finally:
        engine.dispose()
    base = live_server.base_url
    page.goto(f"{base}/login")
    page.fill("input[name=email]", account.email)
    page.fill("input[name=password]", account.password)
    page.click("button[type=submit]")
    page.wait_for_url(f"{base}/experimenter")
    page.goto(f"{base}/experimenter/studies")
    page.click("#new-study")
    page.wait_for_url(f"{base}/experimenter/studies/new")
    page.wait_for_function(
        "() => document.getElementById('study-template').dataset.loaded === 'true'",
        timeout=TIMEOUT_MS,
    )
    page.select_option("#study-template", "apple")
    assert page.input_value("[data-field=slug]") == "apple-study"
    assert page.input_value("[data-field=game]") == "apple"
    assert page.is_checked("[data-field=practice]")
    rows = page.locator(".source-row")
    assert rows.count() == 4
    assert rows.nth(0).locator("[data-source=kind]").input_value() == "human"
    for index in range(1, 4):
        row = rows.nth(index)
        assert row.locator("[data-source=kind]").input_value() == "policy"
        row.locator("[data-source=policy]").fill(str(policy_id))
    rows.nth(3).locator(".remove-source").click()
    assert rows.count() == 3
    assert rows.nth(2).locator("[data-source=attention]").input_value() == ""
    rows.nth(2).locator("[data-source=attention]").select_option("machine")

    page.fill("[data-field=slug]", "Bad Slug!")
    page.click("#study-form button[type=submit]")
    error = page.wait_for_selector("[data-error-for=slug]:not([hidden])", timeout=TIMEOUT_MS)
    assert (error.text_content() or "").startswith("The slug may hold only lower-case letters")
    assert page.url.endswith("/experimenter/studies/new")

    page.fill("[data-field=slug]", "apple-browser")
    page.fill("[data-field=completion_code]", "C0DE42")
    page.click("#study-form button[type=submit]")
    page.wait_for_url(f"{base}/experimenter/studies/apple-browser", timeout=TIMEOUT_MS)
    assert page.text_content("#study-status") == "draft"
    study = page.request.get(f"{base}/api/studies/apple-browser").json()
    assert study["status"] == "draft" and study["game"] == "apple"
    assert study["practice"] is True and study["completion_code"] == "C0DE42"
    assert [source["label"] for source in study["sources"]] == ["Human", "DQN teacher", "Imitation"]
    assert [source["attention"] for source in study["sources"]] == [None, None, "machine"]

    # Opened once, the page polls the opening and updates itself (no clicks) until it fails.
    page.click("#open-study")
    page.wait_for_selector("#opening[data-poll-ms]", timeout=TIMEOUT_MS)
    set_first_job(live_server, JobStatus.RUNNING, {"fraction": 0.5})
    page.wait_for_function(
        "() => document.getElementById('opening-jobs').textContent.includes('running, 50 %')",
        timeout=TIMEOUT_MS,
    )
    set_first_job(live_server, JobStatus.FAILED, {"fraction": 0.5}, error="the bot crashed")
    failed = page.wait_for_selector("#opening-error:not(:empty)", timeout=TIMEOUT_MS)
    assert "the bot crashed" in (failed.text_content() or "")
    assert page.get_attribute("#opening", "data-polling") == "stopped"
