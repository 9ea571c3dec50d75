"""The participant's pages in a real browser (Debian's Chromium, driven by Playwright, against a
uvicorn process): each panel shows alone, every game at its own aspect ratio on two window
sizes, a reload mid-game resumes the same episode, the landing page and the icon, and no page
breaks the Content-Security-Policy."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import text

from tests.conftest import LiveServer

PANELS = ("consent", "intro", "stage", "end")
FRAME_SIZES = {"apple": (256, 256), "gopher": (160, 210), "racer": (320, 240)}
WINDOWS = [(1280, 800), (560, 420)]


@pytest.fixture
def watched_page(browser: Any) -> Iterator[tuple[Any, list[str]]]:
    """A page, and the console errors and page errors it reports (CSP violations among them)."""
    context = browser.new_context(viewport={"width": WINDOWS[0][0], "height": WINDOWS[0][1]})
    page = context.new_page()
    problems: list[str] = []
    page.on("console", lambda message: message.type == "error" and problems.append(message.text))
    page.on("pageerror", lambda error: problems.append(str(error)))
    yield page, problems
    context.close()


def visible_panels(page: Any) -> list[str]:
    return [panel for panel in PANELS if page.is_visible(f"#{panel}")]


def wait_for_panel(page: Any, panel: str, timeout_s: float = 15.0) -> None:
    page.wait_for_selector(f"#{panel}", state="visible", timeout=timeout_s * 1000)
    assert visible_panels(page) == [panel]


def test_each_panel_shows_alone(live_server: LiveServer, watched_page: Any) -> None:
    page, problems = watched_page
    page.goto(f"{live_server.base_url}/play/apple")
    wait_for_panel(page, "consent")
    assert page.eval_on_selector("#stage", "el => el.getBoundingClientRect().height") == 0
    page.click("#consent-agree")
    wait_for_panel(page, "intro")
    page.click("#start")
    wait_for_panel(page, "stage")
    page.wait_for_function("() => window.playStats.framesDrawn > 3", timeout=15_000)
    # A second tab of the same person is told why it cannot start, in words, on the start panel
    # (not beside an empty frame).
    second = page.context.new_page()
    second.goto(f"{live_server.base_url}/play/apple")
    wait_for_panel(second, "intro")
    second.click("#start")
    second.wait_for_selector("#notice:not([hidden])", timeout=15_000)
    assert visible_panels(second) == ["intro"]
    notice = second.text_content("#notice") or ""
    assert "another tab or window" in notice and "already_playing" not in notice, notice
    second.close()
    # Stop ends the game there and then, on the end card.
    page.click("#stop")
    wait_for_panel(page, "end")
    assert page.text_content("#end-note") == "You stopped the game."
    # An episode that cannot be resumed ends on the end card, alone.
    gone = "JSON.stringify({episode: 'gone', inputId: 0})"
    page.evaluate(f"sessionStorage.setItem('humanlike.play.apple', {gone})")
    page.reload()
    wait_for_panel(page, "end")
    assert "could not be resumed" in (page.text_content("#end-note") or "")
    assert problems == []


def test_every_game_keeps_its_aspect_ratio_on_any_window(
    live_server: LiveServer, watched_page: Any
) -> None:
    page, problems = watched_page
    page.request.post(f"{live_server.base_url}/api/participants", data={"consent": True})
    for game, (width, height) in FRAME_SIZES.items():
        page.set_viewport_size({"width": WINDOWS[0][0], "height": WINDOWS[0][1]})
        page.goto(f"{live_server.base_url}/play/{game}")
        wait_for_panel(page, "intro")
        page.click("#start")
        page.wait_for_function("() => window.playStats.framesDrawn > 2", timeout=15_000)
        for window_width, window_height in WINDOWS:
            page.set_viewport_size({"width": window_width, "height": window_height})
            time.sleep(0.2)
            box = page.evaluate(
                "(() => { const c = document.getElementById('frame');"
                " const r = c.getBoundingClientRect();"
                " return {w: c.width, h: c.height, rw: r.width, rh: r.height, right: r.right,"
                " bottom: r.bottom, iw: innerWidth, ih: innerHeight}; })()"
            )
            where = (game, window_width, window_height, box)
            assert (box["w"], box["h"]) == (width, height), where
            assert abs(box["rw"] * height / width - box["rh"]) <= 1.0, where
            assert box["right"] <= box["iw"] + 0.5 and box["bottom"] <= box["ih"] + 0.5, where
            scale = box["rw"] / width
            if scale >= 1:  # whole multiples of the frame wherever one fits
                assert abs(scale - round(scale)) < 0.01, where
                assert abs(box["rh"] / height - round(scale)) < 0.01, where
            if window_width == WINDOWS[0][0]:
                assert scale >= 2, where  # a large window shows a large frame
    assert problems == []


def recorded(server: LiveServer) -> tuple[list[Any], list[int], list[str]]:
    engine = server.engine()
    try:
        with engine.connect() as connection:
            episodes = list(connection.execute(text("SELECT id, status, steps FROM episodes")))
            steps = [
                row.index
                for row in connection.execute(text('SELECT "index" FROM steps ORDER BY "index"'))
            ]
            events = [
                row.kind
                for row in connection.execute(text("SELECT kind FROM episode_events ORDER BY id"))
            ]
        return episodes, steps, events
    finally:
        engine.dispose()


def test_a_reload_mid_game_resumes_the_same_episode(
    live_server: LiveServer, watched_page: Any
) -> None:
    page, problems = watched_page
    page.goto(f"{live_server.base_url}/play/apple")
    page.click("#consent-agree")
    wait_for_panel(page, "intro")
    page.click("#start")
    page.wait_for_function("() => window.playStats.framesDrawn > 5", timeout=15_000)
    page.keyboard.down("ArrowRight")
    time.sleep(3.0)
    page.keyboard.up("ArrowRight")
    episode = page.evaluate("window.playStats.episode")
    assert episode

    page.reload()
    page.wait_for_function(
        f"() => window.playStats.episode === {episode!r} && window.playStats.framesDrawn > 3",
        timeout=15_000,
    )
    assert visible_panels(page) == ["stage"]
    assert "resum" in (page.text_content("#status") or "").lower()
    # Input ids keep counting across the reload: keys still steer the game.
    page.keyboard.down("ArrowLeft")
    time.sleep(0.5)
    page.keyboard.up("ArrowLeft")
    stats = page.evaluate("window.playStats")
    assert stats["errors"] == [] and stats["inputsSent"] >= 2, stats

    wait_for_panel(page, "end", timeout_s=40)
    time.sleep(0.6)  # the recorder's last flush
    episodes, steps, events = recorded(live_server)
    assert [(row.id, row.status) for row in episodes] == [(episode, "completed")]
    assert steps == list(range(episodes[0].steps)) and len(steps) == 900, steps[:5]
    assert "disconnect" in events and "reconnect" in events, events
    assert page.evaluate("sessionStorage.length") == 0  # nothing left to resume
    assert problems == []


def test_the_landing_page_and_the_icon(live_server: LiveServer, watched_page: Any) -> None:
    page, problems = watched_page
    response = page.goto(f"{live_server.base_url}/")
    assert response is not None and response.status == 200
    assert page.url == f"{live_server.base_url}/"
    assert "HumanLike" in (page.text_content("h1") or "")
    assert page.get_attribute("a[href='/login']", "href") == "/login"
    icon = page.get_attribute("link[rel='icon']", "href")
    assert icon
    for path in (icon, "/favicon.ico"):
        answer = page.request.get(f"{live_server.base_url}{path}")
        assert answer.status == 200, path
        assert answer.headers["content-type"].startswith(("image/svg+xml", "image/x-icon")), path
        assert len(answer.body()) > 50
    # The staff link still leads to the login form.
    page.click("a[href='/login']")
    page.wait_for_selector("form[action='/login']")
    assert problems == []
