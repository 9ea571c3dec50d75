"""A real browser plays Apple: Debian's Chromium, driven by Playwright, against a uvicorn process.

It consents, starts, holds ArrowRight and then ArrowDown for a while each, and checks that
frames were drawn on the canvas and that the recorded actions (and the avatar positions in the
recorded observations) moved right, then down. It also hides the tab and checks the recorded
pause.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
from sqlalchemy import text

from tests.conftest import LiveServer

ACTION_RIGHT = 5
ACTION_DOWN = 7
HOLD_S = 1.5


def recorded(server: LiveServer) -> tuple[Any, list[Any], list[Any], Any]:
    engine = server.engine()
    try:
        with engine.connect() as connection:
            episode = connection.execute(
                text("SELECT id, source, participant_id, observation_dtype FROM episodes")
            ).one()
            steps = list(
                connection.execute(
                    text(
                        'SELECT "index", action, observation, input_id, seen_seq FROM steps '
                        'WHERE episode_id = :id ORDER BY "index"'
                    ),
                    {"id": episode.id},
                )
            )
            events = list(
                connection.execute(
                    text("SELECT kind, detail FROM episode_events WHERE episode_id = :id"),
                    {"id": episode.id},
                )
            )
            participant = connection.execute(
                text("SELECT prolific_pid, mturk_worker_id FROM participants")
            ).one()
        return episode, steps, events, participant
    finally:
        engine.dispose()


def test_chromium_plays_apple_and_the_recorded_actions_follow_the_keys(
    live_server: LiveServer, page: Any
) -> None:
    page.goto(f"{live_server.base_url}/play/apple?PROLIFIC_PID=pp-1&workerId=w-1")
    page.click("#consent-agree")
    page.wait_for_selector("#intro:not([hidden])")
    page.click("#start")
    page.wait_for_function("() => window.playStats.framesDrawn > 5", timeout=15_000)

    page.keyboard.down("ArrowRight")
    time.sleep(HOLD_S)
    page.keyboard.up("ArrowRight")
    page.keyboard.down("ArrowDown")
    time.sleep(HOLD_S)
    page.keyboard.up("ArrowDown")
    time.sleep(0.3)
    stats = page.evaluate("window.playStats")
    time_left_text = page.text_content("#time-left")

    # The page hides: the game pauses and the pause is recorded.
    page.evaluate(
        "Object.defineProperty(document, 'hidden', {value: true, configurable: true});"
        "document.dispatchEvent(new Event('visibilitychange'))"
    )
    time.sleep(1.0)  # longer than the recorder's flush interval

    assert stats["framesDrawn"] > 60, stats
    assert stats["inputsSent"] >= 4 and stats["errors"] == [], stats
    assert time_left_text is not None and float(time_left_text) < 30.0

    episode, steps, events, participant = recorded(live_server)
    assert episode.source == "human" and episode.participant_id is not None
    assert (participant.prolific_pid, participant.mturk_worker_id) == ("pp-1", "w-1")
    actions = [step.action for step in steps]
    right = [step for step in steps if step.action == ACTION_RIGHT]
    down = [step for step in steps if step.action == ACTION_DOWN]
    # About HOLD_S seconds of each at 30 steps per second (loose: the machine may be loaded).
    assert len(right) > 20 and len(down) > 20, actions
    assert max(s.index for s in right) < min(s.index for s in down), "right came before down"
    assert all(step.input_id is not None and step.seen_seq is not None for step in right + down)

    def avatar(step: Any) -> np.ndarray:
        return np.frombuffer(step.observation, dtype=episode.observation_dtype)[:2]

    by_index = {step.index: step for step in steps}
    moved_right = avatar(by_index[right[-1].index + 1]) - avatar(right[0])
    moved_down = avatar(by_index[down[-1].index + 1]) - avatar(down[0])
    assert moved_right[0] > 0.1 and abs(moved_right[1]) < 1e-6, moved_right
    assert moved_down[1] > 0.1 and abs(moved_down[0]) < 1e-6, moved_down
    details = [(kind, json.loads(d) if isinstance(d, str) else d) for kind, d in events]
    assert ("pause", {"reason": "hidden"}) in details, events
