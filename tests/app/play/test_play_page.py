"""The play page, participants and the socket's input checks, through the app in-process."""

from __future__ import annotations

import json
from typing import Any

import pytest
from sqlalchemy import Engine, select
from starlette.websockets import WebSocketDisconnect

from app.db import make_session_factory
from app.models import Participant
from app.settings import Settings


def page_config(html: str) -> dict[str, Any]:
    start = html.index('<script type="application/json" id="play-config">') + len(
        '<script type="application/json" id="play-config">'
    )
    return json.loads(html[start : html.index("</script>", start)])


@pytest.mark.parametrize("game", ["apple", "gopher", "racer"])
def test_every_game_has_a_page_with_consent_first(client: Any, game: str) -> None:
    response = client.get(f"/play/{game}")
    assert response.status_code == 200
    config = page_config(response.text)
    assert config["game"] == game and config["consented"] is False
    assert config["keys"] and config["gamepad"] == (game == "racer")
    assert "research study" in response.text  # the default consent text


def test_unknown_game_page_is_404(client: Any) -> None:
    response = client.get("/play/chess")
    assert response.status_code == 404
    assert response.json()["error"] == {
        "code": "unknown_game",
        "message": "There is no game called “chess”. The games are apple, gopher and racer.",
    }
    page = client.get("/play/chess", headers={"accept": "text/html"})
    assert page.status_code == 404 and "The games are apple, gopher and racer." in page.text
    assert "[" not in page.text.split("<main", 1)[1]


def test_consent_creates_a_participant_with_the_recruiting_ids(
    client: Any, settings: Settings, migrated_engine: Engine
) -> None:
    page = client.get("/play/apple?PROLIFIC_PID=p1&STUDY_ID=s1&SESSION_ID=x1&hitId=h1")
    identifiers = page_config(page.text)["identifiers"]
    assert identifiers == {
        "prolific_pid": "p1",
        "study_id": "s1",
        "session_id": "x1",
        "hit_id": "h1",
    }
    response = client.post("/api/participants", json={"consent": True, **identifiers})
    assert response.status_code == 201 and len(response.json()["token"]) > 20
    assert page_config(client.get("/play/apple").text)["consented"] is True
    with make_session_factory(migrated_engine)() as session:
        (participant,) = session.scalars(select(Participant)).all()
    assert (participant.prolific_pid, participant.prolific_study_id) == ("p1", "s1")
    assert (participant.prolific_session_id, participant.mturk_hit_id) == ("x1", "h1")
    assert participant.consent_version == settings.consent_version
    assert participant.consent_at is not None
    assert client.post("/api/participants", json={"consent": True, "x": 1}).status_code == 422


def test_the_racer_refuses_axes_its_key_map_cannot_take(client: Any) -> None:
    client.post("/api/participants", json={"consent": True})
    with client.websocket_connect("/ws/play/racer") as socket:
        socket.send_text(json.dumps({"type": "start", "seed": 1}))
        assert json.loads(socket.receive_text())["type"] == "episode"
        socket.send_text(
            json.dumps({"type": "input", "id": 1, "keys": [], "axes": [0.5], "seen": 0})
        )
        while True:
            message = socket.receive()
            if message.get("text") and json.loads(message["text"])["type"] == "error":
                error = json.loads(message["text"])
                break
        assert error["code"] == "bad_message" and "axes" in error["message"]
        socket.send_text(
            json.dumps({"type": "input", "id": 2, "keys": [], "axes": [0.5, 1.0], "seen": 0})
        )
        socket.send_text(json.dumps({"type": "stop"}))
        while True:
            message = socket.receive()
            if message.get("text"):
                parsed = json.loads(message["text"])
                assert parsed["type"] != "error", parsed
                if parsed["type"] == "end":
                    break


def test_a_socket_for_an_unknown_game_is_closed_with_1008(client: Any) -> None:
    with client.websocket_connect("/ws/play/chess") as socket:
        assert json.loads(socket.receive_text())["code"] == "unknown_game"
        with pytest.raises(WebSocketDisconnect) as closed:
            socket.receive_text()
    assert closed.value.code == 1008


def test_playing_needs_a_consenting_participant(client: Any) -> None:
    refused = client.post("/api/participants", json={"consent": False})
    assert refused.status_code == 400
    assert refused.json()["error"]["code"] == "consent_required"
    with client.websocket_connect("/ws/play/apple") as socket:
        socket.send_text(json.dumps({"type": "start", "seed": None}))
        error = json.loads(socket.receive_text())
    assert error["code"] == "consent_required"
