"""The staff pages in a real browser (Debian's Chromium through Playwright, a uvicorn process and
a worker process on one SQLite database). `wait_for_function` predicates are functions, not
expressions: the pages' Content-Security-Policy forbids evaluating strings.

- An admin follows a running `sleep` job on the job list until its bar reads 100 %, sees a
  launch form's inline error for a bad value, and a list field left empty is left out of the
  launch request (the default), not sent as `[]`, as is a yes-or-no setting left at its default.
- An experimenter finds a recorded bot episode on the recordings page and replays it: frames are
  drawn on the canvas.
- The full flow: an admin picks bot demos on the `train_student` form (the picker counts them),
  launches a short job, watches its bar reach 100 %, opens the policy, sees its timing
  histograms drawn beside its demonstrators' as the job stored them, and watches it play.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, create_engine

from app.db import make_session_factory
from app.jobs.queue import enqueue
from app.models import Policy, Role
from app.tasks import KINDS
from app.web.timing import PLOT_H
from tests.conftest import LiveServer, add_account, start_server
from tests.console_support import cut_episode, record_bot_episodes
from tests.worker_support import running_worker

TIMEOUT_MS = 60_000


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    live = start_server(tmp_path / "live-data")
    yield live
    live.stop()


@pytest.fixture
def engine(server: LiveServer) -> Iterator[Engine]:
    engine = create_engine(f"sqlite:///{server.data_dir / 'humanlike.db'}")
    yield engine
    engine.dispose()


@pytest.fixture
def worker(server: LiveServer) -> Iterator[subprocess.Popen[bytes]]:
    with running_worker(server) as process:
        yield process


def log_in(page: Any, server: LiveServer, engine: Engine, role: Role) -> None:
    account = add_account(engine, f"{role.value}@example.org", role)
    page.goto(f"{server.base_url}/login")
    page.fill("input[name=email]", account.email)
    page.fill("input[name=password]", account.password)
    page.click("button[type=submit]")
    page.wait_for_url(f"{server.base_url}/{role.value}")


def test_an_admin_follows_a_sleep_job_to_100_percent_and_sees_an_inline_error(
    server: LiveServer, engine: Engine, worker: Any, page: Any
) -> None:
    log_in(page, server, engine, Role.ADMIN)
    page.click("nav >> text=Jobs")
    page.wait_for_url(f"{server.base_url}/console/jobs")
    with make_session_factory(engine)() as session:
        job_id = enqueue(session, KINDS["sleep"], {"seconds": 3.0}).id
        session.commit()
    row = f'tr[data-job-id="{job_id}"]'
    page.wait_for_selector(row, timeout=TIMEOUT_MS)  # the list picks up the new job by itself
    seen: set[float] = set()

    def fraction() -> float:
        value = float(page.get_attribute(f"{row} .bar", "data-fraction") or 0)
        seen.add(value)
        return value

    page.wait_for_function(
        f"() => document.querySelector('{row}').dataset.status === 'running'", timeout=TIMEOUT_MS
    )
    page.wait_for_function(
        f"() => Number(document.querySelector('{row} .bar').dataset.fraction) > 0.1",
        timeout=TIMEOUT_MS,
    )
    fraction()
    page.wait_for_function(
        f"() => document.querySelector('{row}').dataset.status === 'succeeded'",
        timeout=TIMEOUT_MS,
    )
    assert fraction() == 1.0
    assert page.text_content(f"{row} .pct") == "100 %"
    assert any(0 < value < 1 for value in seen), seen
    width = page.evaluate(f"document.querySelector('{row} .fill').style.width")
    assert width == "100%"

    page.goto(f"{server.base_url}/console/jobs/{job_id}")
    page.wait_for_selector("#job-page[data-status=succeeded]")
    assert "slept_s" in (page.text_content("#job-result") or "")

    page.goto(f"{server.base_url}/console/launch/sleep")
    assert page.input_value("[data-field=step_s]") == "0.05"
    page.fill("[data-field=seconds]", "-5")
    page.click("#launch-form button[type=submit]")
    error = page.wait_for_selector("[data-error-for=seconds]:not([hidden])", timeout=TIMEOUT_MS)
    assert "greater than or equal to 0" in (error.text_content() or "")
    assert page.url.endswith("/console/launch/sleep")

    # A list field left empty is left out (the kind's default, the game's preset), never `[]`.
    posted: list[Any] = []

    def hold_back(route: Any) -> None:
        posted.append(route.request.post_data_json)
        body = '{"error": {"code": "validation_error", "message": "held back"}}'
        route.fulfill(status=422, content_type="application/json", body=body)

    page.route("**/api/jobs", hold_back)
    page.goto(f"{server.base_url}/console/launch/train_dqn")
    assert page.input_value("[data-field=hidden_sizes]") == ""
    page.click("#launch-form button[type=submit]")
    page.wait_for_selector("#launch-error:not([hidden])", timeout=TIMEOUT_MS)
    assert [body["kind"] for body in posted] == ["train_dqn"], posted
    # Nor is a yes-or-no setting whose default is the preset (Gopher's teacher uses Double DQN).
    assert not {"hidden_sizes", "double_q"} & set(posted[0]["params"]), posted


def test_an_experimenter_finds_a_bot_episode_and_replays_it(
    server: LiveServer, engine: Engine, page: Any
) -> None:
    (episode_id,) = record_bot_episodes(engine, seed=2)
    cut_episode(engine, episode_id, 60)  # two seconds of replay
    log_in(page, server, engine, Role.EXPERIMENTER)
    assert "1 episodes" not in (page.text_content("main") or "")
    page.click("nav >> text=Recordings")
    page.wait_for_url(f"{server.base_url}/recordings")
    row = page.wait_for_selector(f'tr[data-episode-id="{episode_id}"]')
    assert "bot humanlike" in (row.text_content() or "")
    page.click(f'tr[data-episode-id="{episode_id}"] .replay-link')
    page.wait_for_url(f"{server.base_url}/recordings/{episode_id}")
    page.click("#watch-start")
    page.wait_for_function("() => window.watchStats.framesDrawn > 10", timeout=TIMEOUT_MS)
    page.wait_for_function("() => window.watchStats.ended !== null", timeout=TIMEOUT_MS)
    stats = page.evaluate("window.watchStats")
    assert stats["errors"] == [] and stats["ended"]["steps"] == 60, stats
    assert stats["ended"]["status"] == "completed"
    # Something was drawn: the canvas is not blank.
    colours = page.evaluate(
        """() => { const c = document.getElementById('frame');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        const seen = new Set();
        for (let i = 0; i < d.length; i += 97 * 4) seen.add(d[i] << 16 | d[i+1] << 8 | d[i+2]);
        return seen.size; }"""
    )
    assert colours > 3


def test_an_admin_trains_a_student_on_bot_demos_and_watches_it_play(
    server: LiveServer, engine: Engine, worker: Any, page: Any
) -> None:
    record_bot_episodes(engine, count=2, seed=10)
    log_in(page, server, engine, Role.ADMIN)
    # An export trains no student: the same 1,800 frames are counted without a warning.
    page.goto(f"{server.base_url}/console/launch/export_demos")
    page.wait_for_function(
        "() => document.getElementById('demo-count').dataset.episodes === '2'", timeout=TIMEOUT_MS
    )
    assert page.is_hidden("#demo-warning")
    page.goto(f"{server.base_url}/console/launch/train_student")
    page.uncheck("[data-field='demos.source'] input[value=human]")
    page.check("[data-field='demos.source'] input[value=bot]")
    page.wait_for_function(
        "() => document.getElementById('demo-count').dataset.episodes === '2'", timeout=TIMEOUT_MS
    )
    assert "1800 frames" in (page.text_content("#demo-count") or "")
    # 1,800 frames are fewer than the data-size curves say a student needs: the picker warns.
    page.wait_for_selector("#demo-warning:not([hidden])", timeout=TIMEOUT_MS)
    assert "1,800 frames is fewer than a student needs" in (
        page.text_content("#demo-warning") or ""
    )
    page.fill("[data-field=epochs]", "2")
    page.fill("[data-field=hidden_sizes]", "32")
    page.fill("[data-field=name]", "bot-student")
    page.fill("[data-field=timing_episodes]", "1")
    page.click("#launch-form button[type=submit]")
    page.wait_for_url(f"{server.base_url}/console/jobs/*", timeout=TIMEOUT_MS)
    page.wait_for_selector("#job-page[data-status=succeeded]", timeout=120_000)
    assert page.get_attribute("#job-page .bar", "data-fraction") == "1"
    assert page.text_content("#job-page .pct") == "100 %"
    assert int(page.get_attribute("#curve", "data-points") or 0) >= 1
    page.click("#policy-link")
    page.wait_for_url(f"{server.base_url}/console/policies/*")
    assert "bot-student" in (page.text_content("h1") or "")
    # Its timing beside its demonstrators': per statistic and bin a policy bar and a
    # demonstrators' bar, each as tall as its side's share of values, both on one scale.
    with make_session_factory(engine)() as session:
        policy = session.get_one(Policy, int(page.url.rsplit("/", 1)[-1]))
        stored = policy.metrics["timing_histograms"]["statistics"]
    drawn = page.eval_on_selector_all(
        "rect.timing-bar",
        """bars => bars.map(bar => [bar.closest('figure').dataset.statistic,
                                    bar.classList[1], Number(bar.getAttribute('height'))])""",
    )
    expected = []
    for name, entry in stored.items():
        shares = {
            side: [count / sum(entry[side]["counts"]) for count in entry[side]["counts"]]
            for side in ("policy", "demonstrators")
        }
        top = max(max(values) for values in shares.values())
        for index in range(len(entry["edges"]) - 1):
            for side, values in shares.items():
                expected.append([name, side, pytest.approx(PLOT_H * values[index] / top, abs=0.01)])
    assert {"hold_s", "reaction_s"} <= {name for name, _, _ in drawn} and drawn == expected
    page.click("#watch-start")
    page.wait_for_function("() => window.watchStats.framesDrawn > 10", timeout=TIMEOUT_MS)
    assert page.evaluate("window.watchStats.errors") == []
    page.click("#watch-stop")
    page.wait_for_function("() => window.watchStats.ended !== null", timeout=TIMEOUT_MS)
