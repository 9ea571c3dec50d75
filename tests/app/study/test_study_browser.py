"""A participant's whole study in a real browser (Debian's Chromium through Playwright, a uvicorn
process on SQLite and on PostgreSQL), with real clips rendered by the `render_clips` job (one
second, 64 × 48) into the live server's artifacts folder.

- On a desktop window: consent, instructions, the practice game (Play, a key press, frames drawn
  on the canvas, then stopped to go on), every item (the clip plays to its end before the answer
  buttons come on; answers by click and by the H and M keys, each with a comment), the
  completion code. Then staff close the study and the exported labels.csv holds exactly those
  answers and comments, and the results page's chart draws each source's bar as tall as its
  rate. The results page submitted the study's `comment_themes` job; run, its themes show per
  source with their counts and ties to behaviour, and themes.csv holds the same rows.
- On a phone-sized touch screen, in a paired study: the practice says it needs a keyboard, and
  every item is answered by tapping Left or Right, the two clips side by side (as the buttons
  say) and, with the question and the buttons, on one screen.

Every page of both runs is watched for console errors, page errors and Content-Security-Policy
violations; any one fails the test. Every step of both runs, and the experimenter's study page
open, its close confirmation and its results, pass axe-core with no serious or critical
violation (`tests/axe_support.py`); after consent and on each step the focus moves on to the
step's first control (an item's first answer once its clip has ended), and the answer prompt
is a status region, so that it is announced. `wait_for_function` predicates are functions (the CSP
forbids evaluating strings).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import pytest

from app.models import Role
from app.settings import load_settings
from tests.axe_support import assert_accessible
from tests.conftest import TEST_SECRET_KEY, LiveServer, add_account, log_in
from tests.study_support import add_policy, render_real_clips, study_body

SLUG = "browser-walk"
CODE = "WALK-42"
TIMEOUT_MS = 30_000
PHONE = {"viewport": {"width": 390, "height": 844}, "is_mobile": True, "has_touch": True,
         "device_scale_factor": 3}  # fmt: skip
WATCH_CSP = """window.cspViolations = [];
document.addEventListener("securitypolicyviolation", (event) => {
  const text = "CSP violation: " + event.violatedDirective + " " + event.blockedURI;
  window.cspViolations.push(text);
  console.error(text);
});"""


@pytest.fixture
def staff(live_server: LiveServer) -> Iterator[httpx.Client]:
    """An experimenter's HTTP client on the live server, logged in, CSRF header set."""
    engine = live_server.engine()
    account = add_account(engine, "experimenter@example.org", Role.EXPERIMENTER)
    engine.dispose()
    with httpx.Client(base_url=live_server.base_url, timeout=30.0) as client:
        log_in(client, account)
        yield client


def open_study(live_server: LiveServer, staff: httpx.Client, **overrides: Any) -> None:
    """A study of three sources (people, a policy, a bot), one real clip each, opened;
    `overrides` change the study's fields (`design`)."""
    engine = live_server.engine()
    try:
        policy_id = add_policy(engine)
        body = study_body(policy_id, slug=SLUG, clip_seconds=1.0, clips_per_source=1,
                          practice=True, completion_code=CODE,
                          completion_url=f"{live_server.base_url}/?done={CODE}",
                          **overrides)  # fmt: skip
        created = staff.post("/api/studies", json=body)
        assert created.status_code == 201, created.text
        settings = load_settings(
            data_dir=live_server.data_dir,
            database_url=live_server.database_url,
            secret_key=TEST_SECRET_KEY,
            artifacts_dir=live_server.data_dir / "artifacts",
        )
        # Off the main thread: Playwright's sync API keeps an event loop running on it.
        with ThreadPoolExecutor(1) as pool:
            pool.submit(render_real_clips, settings, engine, SLUG, width=64, height=48).result()
    finally:
        engine.dispose()
    opened = staff.post(f"/api/studies/{SLUG}/open")
    assert opened.status_code == 200 and opened.json()["status"] == "open", opened.text


@pytest.fixture
def watched(browser: Any) -> Iterator[Any]:
    """`watched(**context_options)`: a page in a new context, and the problems it reports."""
    contexts: list[Any] = []

    def make(**options: Any) -> tuple[Any, list[str]]:
        context = browser.new_context(**options)
        contexts.append(context)
        context.add_init_script(WATCH_CSP)
        page = context.new_page()
        problems: list[str] = []

        def console(message: Any) -> None:
            url = (message.location or {}).get("url", "")
            # Before joining, the page asks for an assignment to resume and gets 404.
            expected = url.endswith(f"/api/s/{SLUG}/assignment") and "404" in message.text
            if message.type == "error" and not expected:
                problems.append(f"{message.text} ({url})")

        page.on("console", console)
        page.on("pageerror", lambda error: problems.append(str(error)))
        return page, problems

    yield make
    for context in contexts:
        context.close()


def focused(page: Any) -> str:
    return str(page.evaluate("() => document.activeElement && document.activeElement.id"))


def consent(
    page: Any, base_url: str, tap: bool, pid: str = "walker-1", practice: bool = True
) -> list[str]:
    """Consent, read the instructions, reach the practice (or the first item); the URLs the
    page requests from here on (for `answer_every_item`). Each step passes axe-core, and the
    focus moves on to the next step's first control."""
    requested: list[str] = []
    page.on("request", lambda request: requested.append(request.url))
    page.goto(f"{base_url}/s/{SLUG}?PROLIFIC_PID={pid}")
    page.wait_for_selector("#step-consent", state="visible")
    assert page.is_disabled("#consent-go")
    assert_accessible(page, "the consent step")
    (page.tap if tap else page.click)("#consent-box")
    (page.tap if tap else page.click)("#consent-go")
    page.wait_for_selector("#step-instructions", state="visible", timeout=TIMEOUT_MS)
    assert focused(page) == "instructions-go"
    assert_accessible(page, "the instructions")
    (page.tap if tap else page.click)("#instructions-go")
    if practice:
        page.wait_for_selector("#step-practice", state="visible", timeout=TIMEOUT_MS)
        assert focused(page) == "practice-go"
        assert_accessible(page, "the practice step")
    return requested


def video_state(page: Any) -> Any:
    return page.evaluate(
        "() => { const v = document.querySelector('#item-clips video'); return v && {"
        " ended: v.ended, paused: v.paused, time: v.currentTime, duration: v.duration,"
        " error: v.error && v.error.message, problems: window.cspViolations}; }"
    )


def answer_every_item(
    page: Any, requested: list[str], how: list[str], each: Callable[[Any], None] | None = None
) -> list[tuple[str, str]]:
    """Answer each item (`how[i]`: "click", "tap", "h" or "m") once its clip has ended, with a
    comment, after `each(page)` looked at it; the (answer, comment) pairs given. A click or a
    tap answers the second button on even items, the first on odd ones. On each item the
    progress bar's value is the number answered, and the next item's clips have been requested
    (preloaded: in `requested`, the page's requests) by the time it is answered."""
    origin = page.evaluate("() => location.origin")
    items = page.request.get(f"{origin}/api/s/{SLUG}/assignment").json()["items"]
    given = []
    for index, way in enumerate(how):
        page.wait_for_selector("#step-item", state="visible", timeout=TIMEOUT_MS)
        page.wait_for_function(
            "(k) => document.getElementById('item-progress').textContent.startsWith('Item ' + k)",
            arg=index + 1,
            timeout=TIMEOUT_MS,
        )
        bar = page.locator("#item-bar")
        assert bar.get_attribute("role") == "progressbar"
        values = [bar.get_attribute(f"aria-value{name}") for name in ("min", "now", "max")]
        assert values == ["0", str(index), str(len(how))], values
        try:
            page.wait_for_selector("#item-answers button:not([disabled])", timeout=TIMEOUT_MS)
        except Exception as error:
            state = video_state(page)
            hint = page.text_content("#item-hint")
            raise AssertionError(f"the clip did not play to its end: {state}, {hint}") from error
        # The prompt is announced (a status region) and the first answer has the focus.
        assert page.get_attribute("#item-hint", "role") == "status"
        assert page.text_content("#item-hint") == "Your answer?"
        assert page.evaluate("() => document.activeElement.dataset.answer") == options_of(page)[0]
        assert_accessible(page, f"item {index + 1}")
        clip = page.evaluate(
            "() => { const v = document.querySelector('#item-clips video');"
            " return {ended: v.ended, controls: v.controls, muted: v.muted,"
            " time: v.currentTime, duration: v.duration}; }"
        )
        assert clip["ended"] and not clip["controls"] and clip["muted"], clip
        assert clip["duration"] > 0.5 and clip["time"] >= clip["duration"] - 0.05, clip
        if index + 1 < len(how):
            for address in items[index + 1]["clips"]:
                assert f"{origin}{address}" in requested, (address, requested)
        if each is not None:
            each(page)
        comment = f"note {index}: {way}, smooth moves"
        page.fill("#item-comment", comment)
        options = options_of(page)
        answer = {"h": "human", "m": "machine"}.get(way) or options[(index + 1) % 2]
        if way in ("h", "m"):
            page.click("#item-progress")  # out of the comment box: keys answer there
            page.keyboard.press(way.upper())
        else:
            button = f"#item-answers button[data-answer={answer}]"
            (page.tap if way == "tap" else page.click)(button)
        given.append((answer, comment))
        if index + 1 < len(how):
            page.wait_for_function(
                "(k) => document.getElementById('item-progress').textContent"
                ".startsWith('Item ' + k)",
                arg=index + 2,
                timeout=TIMEOUT_MS,
            )
    page.wait_for_selector("#step-done", state="visible", timeout=TIMEOUT_MS)
    assert page.text_content("#done-code") == CODE
    assert_accessible(page, "the completion step")
    return given


def options_of(page: Any) -> list[str]:
    """The answers of the item's buttons, in their order."""
    options: list[str] = page.eval_on_selector_all(
        "#item-answers button", "(buttons) => buttons.map((button) => button.dataset.answer)"
    )
    return options


def exported_labels(staff: httpx.Client) -> list[dict[str, str]]:
    closed = staff.post(f"/api/studies/{SLUG}/close")
    assert closed.status_code == 200 and closed.json()["status"] == "closed", closed.text
    response = staff.get(f"/api/studies/{SLUG}/export/labels.csv")
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


def assert_the_chart_follows_the_rates(page: Any) -> None:
    """Each bar of the results chart is as wide as drawn and as tall as its source's rate of the
    results table (0 to 1 over the chart's 180 px), standing on the base line."""
    rates = page.eval_on_selector_all(
        "#source-table tbody tr", "(rows) => rows.map((row) => row.cells[7].textContent)"
    )
    bars = page.eval_on_selector_all(
        "#rate-chart rect.bar",
        "(bars) => bars.map((bar) => { const box = bar.getBoundingClientRect();"
        " const chart = bar.ownerSVGElement.getBoundingClientRect();"
        " return {width: box.width, height: box.height, bottom: box.bottom - chart.top}; })",
    )
    assert len(bars) == len(rates) == 3, (bars, rates)
    for bar, cell in zip(bars, rates, strict=True):
        rate = float(cell.split(" ")[0] or 0)
        assert bar["width"] == pytest.approx(48, abs=0.5), (bar, cell)
        assert bar["height"] == pytest.approx(180 * rate, abs=0.5), (bar, cell)
        assert bar["bottom"] == pytest.approx(190, abs=0.5), (bar, cell)
    assert {round(bar["height"]) for bar in bars} == {0, 180}, bars  # answers 0 and 1 per source


def assert_the_themes_show_once_their_job_ran(live_server: LiveServer, page: Any) -> None:
    """The results page submitted the study's `comment_themes` job; once it has run, the page
    shows its themes per source as the job stored them (counts by answer, the tie to behaviour
    with the real clips' values), and themes.csv holds a row per source and theme shown."""
    from sqlalchemy import select

    from app.db import make_session_factory
    from app.jobs.submit import run_job_in_process
    from app.models import Job, JobStatus
    from app.tasks import KINDS

    assert page.get_attribute("#themes", "data-state") == "pending"
    engine = live_server.engine()
    try:
        with make_session_factory(engine)() as session:
            job_id = session.scalars(select(Job.id).where(Job.kind == "comment_themes")).one()
    finally:
        engine.dispose()
    with ThreadPoolExecutor(1) as pool:
        run = pool.submit(run_job_in_process, live_server.settings(), KINDS, job_id)
        finished = run.result()
    assert finished.status == JobStatus.SUCCEEDED, finished.error
    result = dict(finished.result or {})
    assert result["comments"] == 3
    # Real clips of real episodes: the human source's behaviour is measured.
    assert result["human"]["reaction_s"] is not None and result["human"]["hold_s"] is not None
    page.reload()
    page.wait_for_selector("#themes-summary", state="visible", timeout=TIMEOUT_MS)
    shown = page.eval_on_selector_all(
        "#themes table.themes-table tr.theme-row",
        "(rows) => rows.map((row) => ({source: row.closest('table').dataset.source,"
        " theme: row.dataset.theme, cells: [...row.cells].map((cell) => cell.textContent)}))",
    )
    themes = {theme["key"]: theme for theme in result["themes"]}
    expected = [
        (source["label"], theme["key"])
        for source in result["sources"]
        for theme in result["themes"]
        if source["label"] in theme["counts"]
    ]
    assert [(row["source"], row["theme"]) for row in shown] == expected and expected
    ties = {(tie["theme"], tie["source"]): tie for tie in result["ties"]}
    for row in shown:
        cell = themes[row["theme"]]["counts"][row["source"]]
        assert row["cells"][2:4] == [str(cell["human"]), str(cell["machine"])], row
        tie = ties.get((row["theme"], row["source"]))
        assert row["cells"][4] == ("" if tie is None else tie["sentence"]), row
    assert any("against the humans'" in tie["sentence"] for tie in ties.values()), ties
    link = page.get_attribute("#themes-csv", "href")
    exported = list(
        csv.DictReader(io.StringIO(page.request.get(f"{live_server.base_url}{link}").text()))
    )
    assert [(row["source_label"], row["theme"]) for row in exported] == expected
    assert_accessible(page, "the results page with its themes")


@pytest.mark.usefixtures("one_torch_thread")
def test_a_participant_completes_a_study_in_the_browser(
    live_server: LiveServer, staff: httpx.Client, watched: Any
) -> None:
    open_study(live_server, staff)
    page, problems = watched(viewport={"width": 1280, "height": 800})
    requested = consent(page, live_server.base_url, tap=False)
    assert page.is_visible("#practice-needs") and not page.is_visible("#practice-phone")

    page.click("#practice-go")
    page.wait_for_function(
        "() => window.practiceStats && window.practiceStats.episode !== null", timeout=TIMEOUT_MS
    )
    page.keyboard.down("ArrowRight")
    page.wait_for_function("() => window.practiceStats.framesDrawn > 10", timeout=TIMEOUT_MS)
    page.keyboard.up("ArrowRight")
    stats = page.evaluate("() => window.practiceStats")
    assert stats["inputsSent"] >= 2, stats
    colours = page.evaluate(
        """() => { const c = document.getElementById('practice-frame');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        const seen = new Set();
        for (let i = 0; i < d.length; i += 97 * 4) seen.add(d[i] << 16 | d[i+1] << 8 | d[i+2]);
        return seen.size; }"""
    )
    assert colours > 3
    assert "continue" in (page.text_content("#practice-skip") or "")
    page.click("#practice-skip")

    given = answer_every_item(page, requested, ["click", "h", "m"])
    assert page.get_attribute("#done-back", "href") == f"{live_server.base_url}/?done={CODE}"
    state = page.request.get(f"{live_server.base_url}/api/s/{SLUG}/assignment").json()
    assert state["practice"]["done"] is True and state["completion"]["code"] == CODE, state

    # The experimenter copies the participants' link, then closes the study (confirming it).
    clipboard = ["clipboard-read", "clipboard-write"]
    staff_page, staff_problems = watched(viewport={"width": 1280, "height": 800},
                                         permissions=clipboard)  # fmt: skip
    staff_page.context.add_cookies([{"name": "humanlike_session", "url": live_server.base_url,
                                     "value": staff.cookies["humanlike_session"]}])  # fmt: skip
    study_url = f"{live_server.base_url}/experimenter/studies/{SLUG}"
    staff_page.goto(study_url)
    assert_accessible(staff_page, "the open study's page")
    staff_page.click("[data-copy=participant-url]")
    staff_page.wait_for_function(
        "() => document.getElementById('copy-status').textContent === 'Copied.'"
    )
    copied = staff_page.evaluate("() => navigator.clipboard.readText()")
    assert copied == f"{live_server.base_url}/s/{SLUG}"
    staff_page.click("#close-study")
    staff_page.wait_for_selector("#confirm-close", timeout=TIMEOUT_MS)
    assert_accessible(staff_page, "the close confirmation")
    assert "cannot be opened again" in (staff_page.text_content("main") or "")
    assert staff.get(f"/api/studies/{SLUG}").json()["status"] == "open"
    staff_page.click("#confirm-close")
    staff_page.wait_for_url(study_url, timeout=TIMEOUT_MS)
    assert staff_page.text_content("#study-status") == "closed"
    assert_accessible(staff_page, "the results page")
    assert_the_chart_follows_the_rates(staff_page)
    assert_the_themes_show_once_their_job_ran(live_server, staff_page)

    rows = exported_labels(staff)
    assert len(rows) == len(given) == 3
    by_position = sorted(rows, key=lambda row: int(row["position"]))
    assert [(row["answer"], row["comment"]) for row in by_position] == given
    assert len({row["participant"] for row in rows}) == 1
    assert all(int(row["watched_ms"]) > 0 for row in rows)
    assert problems == [] and staff_problems == []


def assert_the_pair_fits_the_phone(page: Any) -> None:
    """The two clips side by side, left and right as the buttons say, inside the screen's width;
    the question, both clips and the answer buttons on one screen (scrolled to the item)."""
    page.evaluate("() => document.getElementById('item-progress').scrollIntoView()")
    box = page.evaluate(
        """() => { const rect = (element) => element.getBoundingClientRect();
        const clips = [...document.querySelectorAll('#item-clips video')].map(rect);
        return {clips: clips.map((r) => ({left: r.left, right: r.right, top: r.top,
                                          bottom: r.bottom})),
                top: rect(document.getElementById('item-progress')).top,
                bottom: rect(document.getElementById('item-answers')).bottom,
                width: innerWidth, height: innerHeight,
                scroll: document.documentElement.scrollWidth}; }"""
    )
    left, right = box["clips"]
    assert abs(left["top"] - right["top"]) < 1 and left["right"] <= right["left"], box
    assert left["left"] >= 0 and right["right"] <= box["width"] and box["scroll"] <= 390, box
    assert right["right"] - left["left"] > 0.7 * box["width"], box  # scaled, not tiny
    assert box["top"] >= 0 and box["bottom"] <= box["height"], box
    assert page.text_content("#item-answers button[data-answer=left]") == "Left (←)"


@pytest.mark.usefixtures("one_torch_thread")
def test_on_a_phone_the_labelling_works_and_the_practice_needs_a_keyboard(
    live_server: LiveServer, staff: httpx.Client, watched: Any
) -> None:
    open_study(live_server, staff, design="paired")
    page, problems = watched(**PHONE)
    requested = consent(page, live_server.base_url, tap=True)
    assert page.is_visible("#practice-phone") and not page.is_visible("#practice-needs")
    assert "needs a keyboard" in (page.text_content("#practice-phone") or "")
    width = page.evaluate("() => document.documentElement.scrollWidth")
    assert width <= 390, width
    page.tap("#practice-skip")

    given = answer_every_item(page, requested, ["tap", "tap"], each=assert_the_pair_fits_the_phone)
    assert {answer for answer, _ in given} == {"left", "right"}
    rows = exported_labels(staff)
    by_position = sorted(rows, key=lambda row: int(row["position"]))
    assert [(row["answer"], row["comment"]) for row in by_position] == given
    assert problems == []
