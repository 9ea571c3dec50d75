"""The ranking, the leaderboard and the planner in a real browser (Debian's Chromium through
Playwright, a uvicorn process on SQLite and on PostgreSQL).

Two closed studies of Apple answered by made-up panels (tests/app/study/test_study_ranking.py's): a
paired one whose sources have a planted Bradley–Terry ordering, and a single one judging two of
the same agents. The paired study's results page ranks its sources in the planted order, as its
ranking.csv does; the list of studies links the leaderboard, whose rows and CSV agree; plan.csv
holds the plan the page shows. On the new-study form the planner follows the fields (the
participants statsmodels' power function gives, a refusal named, the minimum detectable
difference of the target), and the study it creates keeps the plan the form showed. Every page
is watched for console errors, and axe-core checks the three pages; `wait_for_function`
predicates are functions (the CSP forbids evaluating strings).
"""

from __future__ import annotations

import csv
import io
from typing import Any

import httpx
import pytest

from app.study.planning import PlanQuery, plan_study
from tests.app.study.test_study_judge_browser import server_settings
from tests.app.study.test_study_judge_browser import staff as staff  # the fixture, shared
from tests.app.study.test_study_ranking import PLANTED, closed_paired_study, closed_single_study
from tests.axe_support import assert_accessible
from tests.conftest import Account, LiveServer

TIMEOUT_MS = 30_000


def closed_studies(live_server: LiveServer, client: httpx.Client) -> None:
    """tests/app/study/test_study_ranking.py's two closed studies, on the live server's database."""
    engine = live_server.engine()
    try:
        closed_paired_study(client, engine, server_settings(live_server))
        closed_single_study(client, engine, server_settings(live_server))
    finally:
        engine.dispose()


def logged_in(page: Any, base: str, account: Account) -> list[str]:
    problems: list[str] = []

    def console(message: Any) -> None:
        url = (message.location or {}).get("url", "")
        # The planner asked for a plan that plans nothing, on purpose: a 422, shown.
        expected = "/api/studies/plan?" in url and "422" in message.text
        if message.type == "error" and not expected:
            problems.append(f"{message.text} ({url})")

    page.on("console", console)
    page.on("pageerror", lambda error: problems.append(str(error)))
    page.goto(f"{base}/login")
    page.fill("input[name=email]", account.email)
    page.fill("input[name=password]", account.password)
    page.click("button[type=submit]")
    page.wait_for_url(f"{base}/experimenter")
    return problems


def csv_rows(page: Any, address: str) -> list[dict[str, str]]:
    response = page.request.get(address)
    assert response.status == 200, response.text()
    assert response.headers["content-type"].startswith("text/csv")
    return list(csv.DictReader(io.StringIO(response.text())))


def cells(page: Any, selector: str) -> list[list[str]]:
    return page.eval_on_selector_all(
        selector, "(rows) => rows.map((row) => [...row.cells].map((cell) => cell.textContent))"
    )


def test_the_ranking_leaderboard_and_planner_in_chromium(
    live_server: LiveServer, staff: tuple[httpx.Client, Account], page: Any
) -> None:
    """(`staff` and `server_settings` are tests/app/study/test_study_judge_browser.py's.)"""
    client, account = staff
    closed_studies(live_server, client)
    base = live_server.base_url
    problems = logged_in(page, base, account)

    # The paired study's ranking, beside its rates, as ranking.csv has it.
    page.goto(f"{base}/experimenter/studies/apple-pairs")
    page.wait_for_selector("#ranking-table", state="visible", timeout=TIMEOUT_MS)
    shown = cells(page, "#ranking-table tr.ranking-row")
    assert [row[1] for row in shown] == ["Alpha", "Human", "Beta", "Gamma"]
    assert [row[0] for row in shown] == ["1", "2", "3", "4"]
    page.click("#study-plan summary")
    assert_accessible(page, "the paired study's results, its plan open")
    link = page.get_attribute("#ranking-downloads a", "href")
    assert link == "/api/studies/apple-pairs/export/ranking.csv"
    exported = csv_rows(page, f"{base}{link}")
    assert [row["source_label"] for row in exported] == [row[1] for row in shown]
    for row, cell in zip(exported, shown, strict=True):
        assert cell[4].split(" (")[0] == str(round(float(row["strength"]), 3))
        low, high = cell[4].split(" (")[1].rstrip(")").split("–")
        assert float(low) == pytest.approx(float(row["strength_low"]), abs=1e-3)
        assert float(high) == pytest.approx(float(row["strength_high"]), abs=1e-3)
        assert cell[3] == f"{row['wins']} of {row['comparisons']}"
        assert float(low) <= PLANTED[row["source_label"]] <= float(high)
    # Its plan, shown and in plan.csv.
    assert page.is_visible("#study-plan")
    planned = client.get("/api/studies/apple-pairs").json()["plan"]
    assert f"Plan: {planned['participants']} participants" in page.text_content(
        "#study-plan summary"
    )
    plan_link = page.get_attribute("#study-plan a", "href")
    facts = {
        (row["section"], row["name"]): row["value"] for row in csv_rows(page, f"{base}{plan_link}")
    }
    assert facts["plan", "participants"] == str(planned["participants"])
    assert facts["design", "design"] == "paired" and facts["source", "Gamma"] == "bot; bot optimal"
    # A single study has no ranking.
    page.goto(f"{base}/experimenter/studies/apple-single")
    page.wait_for_selector("#source-table", timeout=TIMEOUT_MS)
    assert page.locator("#ranking-table").count() == 0

    # The leaderboard, from the list of studies.
    page.goto(f"{base}/experimenter/studies")
    page.click("#leaderboard-link")
    page.wait_for_url(f"{base}/experimenter/leaderboard/apple", timeout=TIMEOUT_MS)
    rows = cells(page, "#leaderboard-table tr.leaderboard-row")
    assert [row[1] for row in rows] == ["alpha (policy 1)", "beta (policy 2)", "bot optimal"]
    assert "DerSimonian–Laird" in page.text_content("#leaderboard-method")
    assert_accessible(page, "the leaderboard")
    studies = page.eval_on_selector_all(
        "#leaderboard-table tr.leaderboard-row:first-child li",
        "(items) => items.map((i) => i.dataset.study)",
    )
    assert studies == ["apple-pairs", "apple-single"]
    board = csv_rows(page, f"{base}{page.get_attribute('#leaderboard-downloads a', 'href')}")
    pooled = [row for row in board if row["estimate"] in ("pooled", "single study")]
    assert [row["agent"] for row in pooled] == [row[1] for row in rows]
    for row, cell in zip(pooled, rows, strict=True):
        assert cell[3].split(" (")[0] == str(round(float(row["humanness_ratio"]), 3))
    assert pooled[0]["estimate"] == "pooled" and pooled[1]["estimate"] == "single study"

    # The planner on the new-study form follows its fields.
    page.goto(f"{base}/experimenter/studies/new")
    page.fill("[data-field=slug]", "planned")
    page.fill("[data-field=target_participants]", "60")

    def planned_participants(expected: str) -> None:
        page.wait_for_function(
            "(n) => document.getElementById('plan-output').dataset.state === 'ready'"
            " && document.getElementById('plan-participants').textContent === n",
            arg=expected,
            timeout=TIMEOUT_MS,
        )

    one_source = {"clips_per_source": 2, "judged_sources": 1, "target_participants": 60}
    expected = plan_study(PlanQuery(**one_source))
    planned_participants(str(expected["participants"]))
    assert page.text_content("#plan-answers") == str(expected["answers"])
    assert_accessible(page, "the new-study form and its plan")
    below = str(round(expected["detectable_difference"]["below"], 3))
    page.wait_for_function(
        "(d) => document.getElementById('plan-detectable').textContent.startsWith(d)",
        arg=below,
        timeout=TIMEOUT_MS,
    )
    page.fill("[data-plan=difference]", "0.7")
    page.wait_for_function(
        "() => document.getElementById('plan-output').dataset.state === 'error'",
        timeout=TIMEOUT_MS,
    )
    assert "reference_rate − difference" in page.text_content('[data-error-for="plan"]')
    page.fill("[data-plan=difference]", "0.1")
    finer = plan_study(PlanQuery(**one_source, difference=0.1))
    planned_participants(str(finer["participants"]))
    assert finer["participants"] > expected["participants"]
    page.click("#study-form button[type=submit]")
    page.wait_for_url(f"{base}/experimenter/studies/planned", timeout=TIMEOUT_MS)
    assert client.get("/api/studies/planned").json()["plan"] == finer
    assert f"Plan: {finer['participants']} participants" in page.text_content("#study-plan summary")
    assert problems == []
