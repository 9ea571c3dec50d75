"""The machine judge's behaviour statistics on a closed study's results page, in a real browser
(Debian's Chromium through Playwright, a uvicorn process on SQLite): a study of real recorded
Apple episodes (people stood in for by the `humanlike` bot, a policy source relabelled from it,
the `optimal` bot), opened with real clips, closed, then judged by a real `judge` job of the
study. The page shows, per statistic, each source's quantiles and its distance from the human
demos as the job stored them, and behaviour.csv holds the same rows. `wait_for_function`
predicates are functions (the pages' CSP forbids evaluating strings).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import pytest

from agents.behaviour import statistics_of
from app.models import Role
from app.settings import Settings, load_settings
from tests.conftest import TEST_SECRET_KEY, LiveServer, add_account, log_in
from tests.study_support import add_policy, render_real_clips, study_body

pytestmark = [
    pytest.mark.parametrize("db_url", ["sqlite"], indirect=True),
    pytest.mark.usefixtures("one_torch_thread"),
]
SLUG = "judge-walk"
TIMEOUT_MS = 30_000
SOURCES = ["Human", "DQN", "Scripted"]


@pytest.fixture
def staff(live_server: LiveServer) -> Iterator[tuple[httpx.Client, Any]]:
    """An experimenter's HTTP client on the live server (logged in, CSRF header set) and the
    account, to log the browser in too."""
    engine = live_server.engine()
    account = add_account(engine, "experimenter@example.org", Role.EXPERIMENTER)
    engine.dispose()
    with httpx.Client(base_url=live_server.base_url, timeout=30.0) as client:
        log_in(client, account)
        yield client, account


def server_settings(live_server: LiveServer) -> Settings:
    return load_settings(
        data_dir=live_server.data_dir,
        database_url=live_server.database_url,
        secret_key=TEST_SECRET_KEY,
        artifacts_dir=live_server.data_dir / "artifacts",
    )


def judge_closed_study(live_server: LiveServer, client: httpx.Client) -> dict[str, Any]:
    """Create, open (real clips of 1 s), close and judge the study; the judge job's result."""
    from app.db import make_session_factory
    from app.jobs.submit import run_job_in_process, submit_job
    from app.models import JobStatus
    from app.tasks import KINDS

    settings = server_settings(live_server)
    engine = live_server.engine()
    try:
        body = study_body(add_policy(engine), slug=SLUG, clip_seconds=1.0, clips_per_source=2)
        created = client.post("/api/studies", json=body)
        assert created.status_code == 201, created.text
        # Off the main thread: Playwright's sync API keeps an event loop running on it.
        with ThreadPoolExecutor(1) as pool:
            pool.submit(render_real_clips, settings, engine, SLUG, width=64, height=48).result()
        opened = client.post(f"/api/studies/{SLUG}/open")
        assert opened.status_code == 200, opened.text
        closed = client.post(f"/api/studies/{SLUG}/close")
        assert closed.status_code == 200, closed.text
        with make_session_factory(engine)() as session:
            job = submit_job(
                session, KINDS, "judge", {"study": SLUG, "window_s": 10, "bootstrap": 20}
            )
            session.commit()
            job_id = job.id
        with ThreadPoolExecutor(1) as pool:
            finished = pool.submit(run_job_in_process, settings, KINDS, job_id).result()
        assert finished.status == JobStatus.SUCCEEDED, finished.error
        return dict(finished.result or {})
    finally:
        engine.dispose()


def test_the_results_page_shows_the_judges_behaviour_statistics_in_chromium(
    live_server: LiveServer, staff: tuple[httpx.Client, Any], page: Any
) -> None:
    client, account = staff
    result = judge_closed_study(live_server, client)
    statistics = result["statistics"]
    assert statistics == [statistic.name for statistic in statistics_of("apple")]
    assert "reaction_s" in statistics and "hold_s" in statistics
    stored = {row["source"]: row for row in result["sources"]}
    assert set(stored) == {"DQN", "Scripted"}

    problems: list[str] = []
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda error: problems.append(str(error)))
    base = live_server.base_url
    page.goto(f"{base}/login")
    page.fill("input[name=email]", account.email)
    page.fill("input[name=password]", account.password)
    page.click("button[type=submit]")
    page.wait_for_url(f"{base}/experimenter")
    page.goto(f"{base}/experimenter/studies/{SLUG}")
    page.wait_for_selector("#behaviour-table", state="visible", timeout=TIMEOUT_MS)

    rows = page.eval_on_selector_all(
        "#behaviour-table tr.behaviour-row",
        "(rows) => rows.map((row) => ({statistic: row.dataset.statistic,"
        " source: row.dataset.source, cells: [...row.cells].map((cell) => cell.textContent)}))",
    )
    assert [(row["statistic"], row["source"]) for row in rows] == [
        (statistic, label) for statistic in statistics for label in SOURCES
    ]
    shown = {(row["statistic"], row["source"]): row["cells"] for row in rows}
    for statistic in statistics:
        for label in SOURCES:
            cells = shown[statistic, label]
            summary = (
                result["human"]["behaviour"] if label == "Human" else stored[label]["behaviour"]
            )[statistic]
            assert int(cells[3]) == summary["values"], (statistic, label, cells)
            if summary["q50"] is not None:
                assert float(cells[6]) == pytest.approx(summary["q50"], rel=1e-3, abs=1e-3)
            if label == "Human":
                assert cells[9:] == ["", ""], (statistic, cells)  # no distance to itself
            elif stored[label]["distances"][statistic]["wasserstein"] is not None:
                distance = stored[label]["distances"][statistic]["wasserstein"]
                point, interval = cells[9].split(" (")
                low, high = (float(x) for x in interval.rstrip(")").split("–"))
                assert float(point) == pytest.approx(distance, rel=1e-3, abs=1e-3)
                assert low <= high, cells
    # The optimal bot turns to a new apple at once; the humanlike stand-ins after 200-300 ms.
    assert float(shown["reaction_s", "Scripted"][6]) < float(shown["reaction_s", "Human"][6])

    link = page.get_attribute("#downloads a[href$='behaviour.csv']", "href")
    assert link == f"/api/studies/{SLUG}/export/behaviour.csv"
    exported = list(csv.DictReader(io.StringIO(page.request.get(f"{base}{link}").text())))
    assert [(row["statistic"], row["source_label"]) for row in exported] == [
        (statistic, label) for statistic in statistics for label in SOURCES
    ]
    scripted = next(
        row
        for row in exported
        if row["source_label"] == "Scripted" and row["statistic"] == "reaction_s"
    )
    assert float(scripted["q50"]) == pytest.approx(
        stored["Scripted"]["behaviour"]["reaction_s"]["q50"], rel=1e-5
    )
    assert page.is_visible("#judge-spearman")
    assert problems == []
