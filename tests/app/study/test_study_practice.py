"""A study's practice game over the play socket (`/ws/play/{game}` through the app, its hub and
its recorder): a `start` naming the caller's assignment is recorded as a practice human demo
linked to that assignment, whose `practice.done` then turns true; another participant's
assignment, another game or a study without practice are refused; a `start` without one records
a plain game as before."""

from __future__ import annotations

import json
from typing import Any

from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import Assignment, Episode, EpisodeSource
from app.settings import Settings
from tests.study_support import add_clips, add_policy, study_body

SLUG = "apple-pilot"


def open_practice_study(staff: Any, engine: Engine, settings: Settings) -> None:
    response = staff.post("/api/studies", json=study_body(add_policy(engine), practice=True))
    assert response.status_code == 201, response.text
    add_clips(engine, SLUG, settings)
    assert staff.post(f"/api/studies/{SLUG}/open").status_code == 200


def texts_until(socket: Any, kind: str) -> list[dict[str, Any]]:
    seen = []
    while True:
        message = socket.receive()
        if message.get("text"):
            parsed = json.loads(message["text"])
            seen.append(parsed)
            if parsed["type"] in (kind, "error"):
                return seen


def play_briefly(person: TestClient, game: str, start: dict[str, Any]) -> dict[str, Any]:
    """Start, press a key, stop; the last text message (the `end`, or an error)."""
    with person.websocket_connect(f"/ws/play/{game}") as socket:
        socket.send_text(json.dumps({"type": "start", "seed": 3, **start}))
        first = texts_until(socket, "episode")[-1]
        if first["type"] == "error":
            return first
        socket.send_text(
            json.dumps({"type": "input", "id": 1, "keys": ["ArrowUp"], "axes": None, "seen": 0})
        )
        socket.send_text(json.dumps({"type": "stop"}))
        return texts_until(socket, "end")[-1]


def test_the_practice_game_is_a_practice_demo_of_the_assignment(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    login(client, experimenter_user)
    open_practice_study(client, migrated_engine, settings)
    person, other = TestClient(client.app), TestClient(client.app)
    joined = person.post(f"/api/s/{SLUG}/join", json={"consent": True}).json()
    token = joined["assignment"]["assignment"]
    assert joined["assignment"]["practice"] == {"game": "apple", "done": False}
    assert other.post(f"/api/s/{SLUG}/join", json={"consent": True}).status_code == 201

    assert play_briefly(other, "apple", {"assignment": token})["code"] == "unknown_assignment"
    assert play_briefly(person, "gopher", {"assignment": token})["code"] == "wrong_game"
    assert play_briefly(person, "apple", {"assignment": "x" * 65})["code"] == "bad_message"
    plain = play_briefly(person, "apple", {})
    ended = play_briefly(person, "apple", {"assignment": token})
    assert plain["type"] == ended["type"] == "end", (plain, ended)
    assert client.app.state.recorder.wait_idle()

    with make_session_factory(migrated_engine)() as session:
        practice = session.get(Episode, ended["episode"])
        assert practice is not None and practice.source == EpisodeSource.HUMAN
        assert (practice.flags or {}).get("practice") is True
        plain_episode = session.get(Episode, plain["episode"])
        assert plain_episode is not None and "practice" not in (plain_episode.flags or {})
        assignment = session.scalars(select(Assignment).where(Assignment.token == token)).one()
        assert assignment.played_episode_id == ended["episode"]
        assert practice.participant_id == assignment.participant_id
    view = person.get(f"/api/s/{SLUG}/assignment").json()
    assert view["practice"] == {"game": "apple", "done": True}


def test_a_study_without_practice_refuses_a_practice_game(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    login(client, experimenter_user)
    client.post("/api/studies", json=study_body(add_policy(migrated_engine)))
    add_clips(migrated_engine, SLUG, settings)
    assert client.post(f"/api/studies/{SLUG}/open").status_code == 200
    person = TestClient(client.app)
    token = person.post(f"/api/s/{SLUG}/join", json={"consent": True}).json()["assignment"]
    assert token["practice"] is None
    refused = play_briefly(person, "apple", {"assignment": token["assignment"]})
    assert refused["code"] == "unknown_assignment"
