"""The whole product walked in Chromium (Debian's, through Playwright), on SQLite and on PostgreSQL:
a uvicorn process and a worker process on one database, as `humanlike run` serves it.

1. A person plays Apple on the play page (consent, Start, keys, frames on the canvas, Stop).
2. An admin logs in, looks at the job list and the users, launches a tiny `train_student` job on
   a recorded bot game (one epoch, one 32-unit layer, no timing rollouts), follows it to 100 %,
   opens its policy and watches it play.
3. An experimenter builds a study on the new-study form (one clip of one second per source: a
   person's game, the admin's new policy, a scripted bot), opens it from its page, which follows
   the worker's recording and rendering by itself until the study is open.
4. Three participants answer every item: two on a desktop window (by clicks; by the H and M
   keys, after a first answer refused `not_watched` has played the clip again), one on a 390 px
   phone screen by taps, who began on a desktop (their link has no attempt id, so the page shows
   a resume code) and goes on on the phone with that code.
5. The experimenter closes the study (confirming), reads the results (three participants, a
   bar per source), previews a clip, and downloads labels.csv, participants.csv and summary.csv
   through the page's links and reads them: every answer given, once, with its comment, each
   participant's Prolific id, each source's count.

Every page on the way passes axe-core with no serious or critical violation
(`tests/axe_support.py`), and reports no console error, page error or Content-Security-Policy
violation. Sizes are the smallest that still exercise each part, to keep the walk short.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import select, update

from app.db import make_session_factory
from app.models import Episode, EpisodeSource, Label, Role
from tests.app.study.test_study_browser import (
    CODE,
    PHONE,
    SLUG,
    WATCH_CSP,
    answer_every_item,
    consent,
)
from tests.axe_support import assert_accessible
from tests.conftest import LiveServer, add_account
from tests.console_support import record_bot_episodes
from tests.worker_support import running_worker

# The walk takes 90 s on SQLite on two cores shared with other work at a load average of 5 to 9,
# about two minutes per database at 14 to 18 and four at 21: more than the suite's 300 s a test.
pytestmark = pytest.mark.timeout(900)
TIMEOUT_MS = 30_000
JOB_TIMEOUT_MS = 240_000
"""Training, recording and rendering on a worker that shares two cores with the rest."""
DESKTOP = {"viewport": {"width": 1280, "height": 800}}


@pytest.fixture
def walk(live_server: LiveServer) -> Iterator[LiveServer]:
    """The live server with a worker beside it, and the games the walk starts from: a bot
    game for the admin's student to learn from, and one game recorded as a person's (a scripted
    player's actions, relabelled), the study's human clip."""
    engine = live_server.engine()
    try:
        record_bot_episodes(engine, count=1, seed=10)
        (person,) = record_bot_episodes(engine, bot="optimal", count=1, seed=30)
        with make_session_factory(engine)() as session:
            session.execute(
                update(Episode)
                .where(Episode.id == person)
                .values(source=EpisodeSource.HUMAN, bot_name=None)
            )
            session.commit()
    finally:
        engine.dispose()
    with running_worker(live_server):
        yield live_server


@pytest.fixture
def pages(browser: Any) -> Iterator[Any]:
    """`pages(**context_options)`: a page in a new context; every console error, page error and
    CSP violation of every page made lands in `pages.problems`."""
    contexts: list[Any] = []
    problems: list[str] = []

    def make(**options: Any) -> Any:
        context = browser.new_context(**options)
        contexts.append(context)
        context.add_init_script(WATCH_CSP)
        page = context.new_page()

        def console(message: Any) -> None:
            url = (message.location or {}).get("url", "")
            # Before joining, the study page asks for an assignment to resume and gets 404; the
            # refusal the walk provokes on purpose is a 422.
            expected = (url.endswith(f"/api/s/{SLUG}/assignment") and "404" in message.text) or (
                url.endswith(f"/api/s/{SLUG}/answers") and "422" in message.text
            )
            if message.type == "error" and not expected:
                problems.append(f"{message.text} ({url})")

        page.on("console", console)
        page.on("pageerror", lambda error: problems.append(str(error)))
        return page

    make.problems = problems  # type: ignore[attr-defined]
    yield make
    for context in contexts:
        context.close()


def log_in(page: Any, server: LiveServer, role: Role) -> None:
    engine = server.engine()
    try:
        account = add_account(engine, f"{role.value}@example.org", role)
    finally:
        engine.dispose()
    page.goto(f"{server.base_url}/login")
    assert_accessible(page, "the login page")
    page.fill("input[name=email]", account.email)
    page.fill("input[name=password]", account.password)
    page.click("button[type=submit]")
    page.wait_for_url(f"{server.base_url}/{role.value}")
    assert_accessible(page, f"the {role.value}'s home page")


def visit(page: Any, url: str, where: str) -> None:
    page.goto(url)
    assert_accessible(page, where)


def play_on_the_play_page(page: Any, base: str) -> None:
    """A person consents, plays Apple for a moment and stops."""
    visit(page, f"{base}/", "the landing page")
    page.goto(f"{base}/play/apple?PROLIFIC_PID=player-1")
    page.wait_for_selector("#consent:not([hidden])")
    assert_accessible(page, "the play page's consent")
    page.click("#consent-agree")
    page.wait_for_selector("#intro:not([hidden])")
    assert_accessible(page, "the play page's introduction")
    page.click("#start")
    page.wait_for_function("() => window.playStats.framesDrawn > 5", timeout=TIMEOUT_MS)
    page.keyboard.down("ArrowRight")
    page.wait_for_function("() => window.playStats.inputsSent >= 1", timeout=TIMEOUT_MS)
    page.keyboard.up("ArrowRight")
    assert_accessible(page, "the play page's game")
    page.click("#stop")
    page.wait_for_selector("#end:not([hidden])", timeout=TIMEOUT_MS)
    assert "You stopped the game." in (page.text_content("#end-note") or "")
    assert_accessible(page, "the play page's end")


def train_and_watch(page: Any, base: str) -> int:
    """The admin's part: the tiny training job followed to its end, its policy watched; the
    policy's id."""
    visit(page, f"{base}/console/jobs", "the job list")
    visit(page, f"{base}/admin/users", "the users page")
    visit(page, f"{base}/console/launch/train_student", "the train_student form")
    page.uncheck("[data-field='demos.source'] input[value=human]")
    page.check("[data-field='demos.source'] input[value=bot]")
    page.wait_for_function(
        "() => document.getElementById('demo-count').dataset.episodes === '1'", timeout=TIMEOUT_MS
    )
    page.fill("[data-field=epochs]", "1")
    page.fill("[data-field=hidden_sizes]", "32")
    page.fill("[data-field=name]", "walk-student")
    page.fill("[data-field=timing_episodes]", "0")
    page.click("#launch-form button[type=submit]")
    page.wait_for_url(f"{base}/console/jobs/*", timeout=TIMEOUT_MS)
    page.wait_for_selector("#job-page[data-status=succeeded]", timeout=JOB_TIMEOUT_MS)
    assert page.text_content("#job-page .pct") == "100 %"
    assert_accessible(page, "the finished job's page")
    page.click("#policy-link")
    page.wait_for_url(f"{base}/console/policies/*")
    assert "walk-student" in (page.text_content("h1") or "")
    assert_accessible(page, "the policy's page")
    policy_id = int(page.url.rsplit("/", 1)[-1])
    page.click("#watch-start")
    page.wait_for_function("() => window.watchStats.framesDrawn > 10", timeout=TIMEOUT_MS)
    assert page.evaluate("() => window.watchStats.errors") == []
    page.click("#watch-stop")
    page.wait_for_function("() => window.watchStats.ended !== null", timeout=TIMEOUT_MS)
    visit(page, f"{base}/console/policies", "the list of policies")
    return policy_id


def build_and_open(page: Any, base: str, policy_id: int) -> None:
    """The experimenter's part before the participants: the study built on the form and opened
    from its page."""
    visit(page, f"{base}/recordings", "the recordings")
    visit(page, f"{base}/experimenter/studies", "the list of studies")
    page.click("#new-study")
    page.wait_for_url(f"{base}/experimenter/studies/new")
    page.wait_for_function(
        "() => document.getElementById('study-template').dataset.loaded === 'true'",
        timeout=TIMEOUT_MS,
    )
    fields = {"slug": SLUG, "title": "The walk", "clip_seconds": "1", "clips_per_source": "1",
              "completion_code": CODE, "completion_url": f"{base}/?done={CODE}",
              "consent_text": "You agree to take part in the walk.",
              "instructions": "Watch each clip, then say who played."}  # fmt: skip
    for name, value in fields.items():
        page.fill(f"[data-field={name}]", value)
    assert not page.is_checked("[data-field=practice]")
    page.click("#add-source")
    page.click("#add-source")
    rows = page.locator(".source-row")
    assert rows.count() == 3
    rows.nth(1).locator("[data-source=label]").fill("Student")
    rows.nth(1).locator("[data-source=kind]").select_option("policy")
    rows.nth(1).locator("[data-source=policy]").fill(str(policy_id))
    rows.nth(2).locator("[data-source=label]").fill("Scripted")
    rows.nth(2).locator("[data-source=kind]").select_option("bot")
    rows.nth(2).locator("[data-source=bot]").fill("optimal")
    assert_accessible(page, "the new-study form")
    page.click("#study-form button[type=submit]")
    study_url = f"{base}/experimenter/studies/{SLUG}"
    page.wait_for_url(study_url, timeout=TIMEOUT_MS)
    assert page.text_content("#study-status") == "draft"
    assert_accessible(page, "the draft study's page")
    page.click("#open-study")
    # An opening job's own page (read-only), then back: the page follows the opening
    # (recording, rendering) by itself and reloads once the study is open.
    job = page.wait_for_selector("#opening-jobs a", timeout=TIMEOUT_MS)
    visit(page, f"{base}{job.get_attribute('href')}", "an opening job's page")
    page.goto(study_url)
    page.wait_for_function(
        "() => document.getElementById('study-status').textContent === 'open'",
        timeout=JOB_TIMEOUT_MS,
    )
    assert_accessible(page, "the open study's page")


def refused_then_replayed(page: Any) -> None:
    """The first item's first answer goes out with a watch time of 0 ms (as after a seek in the
    developer tools): the server refuses it `not_watched`, the page says so and plays the clip
    again from its start, and the answer buttons wait for its end once more."""
    page.wait_for_selector("#item-answers button:not([disabled])", timeout=TIMEOUT_MS)
    page.evaluate(
        "() => { window.plays = 0; document.querySelector('#item-clips video')"
        ".addEventListener('play', () => { window.plays += 1; }); }"
    )
    refused: list[str] = []

    def short_watch(route: Any) -> None:
        body = json.loads(route.request.post_data or "{}")
        refused.append(body["item"])
        route.continue_(post_data=json.dumps({**body, "watched_ms": 0}))

    page.route(f"**/api/s/{SLUG}/answers", short_watch)
    page.click("#item-answers button >> nth=0")
    page.wait_for_selector("#item-error:not([hidden])", timeout=TIMEOUT_MS)
    page.unroute(f"**/api/s/{SLUG}/answers")
    assert "has to be watched to its end" in (page.text_content("#item-error") or "")
    assert page.get_attribute("#item-error", "role") == "alert"
    assert page.text_content("#item-progress", timeout=TIMEOUT_MS).startswith("Item 1 ")
    page.wait_for_function("() => window.plays >= 1", timeout=TIMEOUT_MS)  # played again
    assert len(refused) == 1


def begin_here_go_on_there(desktop: Any, phone: Any, base: str, pid: str) -> list[str]:
    """`pid` consents on `desktop`, reads the resume code its first item shows, and goes on on
    `phone` with the code typed in lower case; the URLs the phone requests (for
    `answer_every_item`)."""
    consent(desktop, base, tap=False, pid=pid, practice=False)
    desktop.wait_for_selector("#resume-line", state="visible", timeout=TIMEOUT_MS)
    code = desktop.text_content("#resume-shown") or ""
    origin = f"{base}/api/s/{SLUG}/assignment"
    assert code and desktop.request.get(origin).json()["resume_code"] == code
    requested: list[str] = []
    phone.on("request", lambda request: requested.append(request.url))
    phone.goto(f"{base}/s/{SLUG}?PROLIFIC_PID={pid}")
    phone.tap("#consent-box")
    phone.tap("#resume summary")
    phone.fill("#resume-code", code.lower())
    assert_accessible(phone, "the consent step with the resume code")
    phone.tap("#resume-go")
    phone.wait_for_selector("#step-instructions", state="visible", timeout=TIMEOUT_MS)
    phone.tap("#instructions-go")
    return requested


def download(page: Any, name: str) -> list[dict[str, str]]:
    """A CSV downloaded through the results page's link, read."""
    with page.expect_download() as event:
        page.click(f"#downloads a[href$='/{name}']")
    path = event.value.path()
    with open(path, encoding="utf-8", newline="") as file:
        return list(csv.DictReader(io.StringIO(file.read())))


@pytest.mark.usefixtures("one_torch_thread")
def test_the_whole_product_in_chromium(walk: LiveServer, pages: Any) -> None:
    base = walk.base_url

    play_on_the_play_page(pages(**DESKTOP), base)

    admin = pages(**DESKTOP)
    log_in(admin, walk, Role.ADMIN)
    policy_id = train_and_watch(admin, base)

    staff = pages(**DESKTOP, accept_downloads=True)
    log_in(staff, walk, Role.EXPERIMENTER)
    build_and_open(staff, base, policy_id)

    given: dict[str, list[tuple[str, str]]] = {}
    first = pages(**DESKTOP)
    requested = consent(first, base, tap=False, pid="walker-1", practice=False)
    given["walker-1"] = answer_every_item(first, requested, ["click", "click", "click"])
    second = pages(**DESKTOP)
    requested = consent(second, base, tap=False, pid="walker-2", practice=False)
    refused_then_replayed(second)
    given["walker-2"] = answer_every_item(second, requested, ["h", "m", "h"])
    phone = pages(**PHONE)
    requested = begin_here_go_on_there(pages(**DESKTOP), phone, base, "walker-3")
    given["walker-3"] = answer_every_item(phone, requested, ["tap", "tap", "tap"])

    staff.reload()
    assert "completed <strong>3</strong>" in staff.content()
    staff.click("#close-study")
    staff.wait_for_selector("#confirm-close", timeout=TIMEOUT_MS)
    assert_accessible(staff, "the close confirmation")
    staff.click("#confirm-close")
    staff.wait_for_url(f"{base}/experimenter/studies/{SLUG}", timeout=TIMEOUT_MS)
    assert staff.text_content("#study-status") == "closed"
    assert_accessible(staff, "the results page")
    assert staff.locator("#participant-table tbody tr").count() == 3
    assert staff.locator("#rate-chart rect.bar").count() == 3
    previews = staff.locator("#clip-previews figure")
    sources = previews.evaluate_all("(figures) => figures.map((f) => f.dataset.clipSource)")
    assert sorted(sources) == ["Human", "Scripted", "Student"]
    staff.evaluate("() => document.querySelector('#clip-previews video').play()")
    staff.wait_for_function(
        "() => document.querySelector('#clip-previews video').currentTime > 0", timeout=TIMEOUT_MS
    )

    labels = download(staff, "labels.csv")
    participants = download(staff, "participants.csv")
    summary = download(staff, "summary.csv")
    by_pid = {row["participant"]: row["prolific_pid"] for row in participants}
    assert sorted(by_pid.values()) == sorted(given)
    for pid, answers in given.items():
        rows = [row for row in labels if by_pid[row["participant"]] == pid]
        rows.sort(key=lambda row: int(row["position"]))
        assert [(row["answer"], row["comment"]) for row in rows] == answers, pid
        assert all(int(row["watched_ms"]) > 0 for row in rows), rows
    assert len(labels) == 9
    assert {row["source_label"]: int(row["n"]) for row in summary} == {
        "Human": 3,
        "Student": 3,
        "Scripted": 3,
    }
    engine = walk.engine()
    try:
        with make_session_factory(engine)() as session:
            assert len(session.scalars(select(Label)).all()) == 9  # the refused answer: none
    finally:
        engine.dispose()
    assert pages.problems == []
