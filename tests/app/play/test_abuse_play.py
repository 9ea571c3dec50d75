"""The abuse the play service holds, in-process: start-and-drop churn on one token (one paused
game per participant, a global bound on paused games), concurrent games per participant, per
client address and in all (`already_playing`, `server_busy`), and a recorder whose writes fail
(a full SQLite file): `/healthz` answers 503 with the reason, players are told
(`recording_stalled`)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, event, select

from app.db import make_session_factory, migrate
from app.models import Episode, EpisodeStatus
from app.settings import load_settings
from app.web.main import create_app
from tests.conftest import TEST_SECRET_KEY


@pytest.fixture
def make_client(migrated_engine: Engine, db_url: str, tmp_path: Path) -> Iterator[Any]:
    clients: list[TestClient] = []

    def make(**overrides: Any) -> TestClient:
        settings = load_settings(
            data_dir=tmp_path / "data",
            database_url=db_url,
            secret_key=TEST_SECRET_KEY,
            **overrides,
        )
        client = TestClient(create_app(settings))
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.__exit__(None, None, None)


def _token(client: Any) -> str:
    response = client.post("/api/participants", json={"consent": True})
    assert response.status_code == 201, response.text
    client.cookies.clear()  # the token alone names the participant
    return str(response.json()["token"])


def _first(socket: Any, *kinds: str) -> dict[str, Any]:
    """The first text message of one of `kinds` or an error."""
    while True:
        message = socket.receive()
        if message.get("text"):
            parsed: dict[str, Any] = json.loads(message["text"])
            if parsed["type"] in kinds or parsed["type"] == "error":
                return parsed


class _Socket:
    def __init__(self, client: Any, path: str) -> None:
        self.context = client.websocket_connect(path)
        self.socket = self.context.__enter__()

    def __exit__(self, *_: Any) -> None:
        self.context.__exit__(None, None, None)


def _start(client: Any, token: str, game: str = "apple") -> tuple[_Socket, dict[str, Any]]:
    opened = _Socket(client, f"/ws/play/{game}?token={token}")
    opened.socket.send_text(json.dumps({"type": "start", "seed": 1}))
    return opened, _first(opened.socket, "episode")


def _wait(predicate: Any, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def test_start_and_drop_churn_on_one_token_keeps_one_paused_game(make_client: Any) -> None:
    client = make_client()
    hub = client.app.state.play_hub
    token = _token(client)
    started = 0
    for _ in range(60):
        context, answer = _start(client, token)
        context.__exit__(None, None, None)
        started += answer["type"] == "episode"
        # The next start may come before the server saw this drop: it is then refused
        # `already_playing`, which is fine; it must never pile up games.
    assert started >= 30
    assert _wait(lambda: len(hub.sessions) <= 1), f"{len(hub.sessions)} games kept"
    assert len(hub.paused) <= 1
    client.app.state.recorder.wait_idle()
    with make_session_factory(client.app.state.engine)() as session:
        episodes = session.scalars(select(Episode)).all()
    assert len(episodes) == started  # every replaced game is kept, abandoned and flagged
    abandoned = [e for e in episodes if e.status == EpisodeStatus.ABANDONED]
    assert len(abandoned) >= started - 1
    assert {e.flags.get("ended_by") for e in abandoned} == {"replaced"}


def test_paused_games_of_all_participants_have_a_global_bound(make_client: Any) -> None:
    client = make_client(play_max_paused=3)
    hub = client.app.state.play_hub
    for _ in range(6):
        context, answer = _start(client, _token(client))
        assert answer["type"] == "episode", answer
        context.__exit__(None, None, None)
    assert _wait(lambda: len(hub.sessions) == 3 and len(hub.paused) == 3), len(hub.sessions)
    client.app.state.recorder.wait_idle()
    with make_session_factory(client.app.state.engine)() as session:
        evicted = session.scalars(
            select(Episode).where(Episode.status == EpisodeStatus.ABANDONED)
        ).all()
    assert len(evicted) == 3 and {e.flags["ended_by"] for e in evicted} == {"evicted"}


def test_one_running_game_per_participant_by_default(make_client: Any) -> None:
    client = make_client()
    token = _token(client)
    first, answer = _start(client, token)
    assert answer["type"] == "episode"
    try:
        for _ in range(5):
            second, refused = _start(client, token, game="gopher")
            second.__exit__(None, None, None)
            assert refused["type"] == "error" and refused["code"] == "already_playing", refused
        other, fine = _start(client, _token(client))  # another participant plays
        assert fine["type"] == "episode", fine
        other.__exit__(None, None, None)
    finally:
        first.__exit__(None, None, None)


@pytest.mark.parametrize(
    ("caps", "said"),
    [
        ({"play_max_games": 2, "play_games_per_participant": 5}, "as many games as it can (2)"),
        ({"play_max_games": 10, "play_games_per_address": 2}, "as one address may (2)"),
    ],
    ids=["in all", "per address"],
)
def test_beyond_a_game_cap_a_third_participants_game_is_refused_server_busy(
    make_client: Any, caps: dict[str, int], said: str
) -> None:
    client = make_client(**caps)
    open_sockets = []
    try:
        for _ in range(2):
            context, answer = _start(client, _token(client))
            assert answer["type"] == "episode", answer
            open_sockets.append(context)
        context, refused = _start(client, _token(client))  # every client has one address
        open_sockets.append(context)
        assert refused["type"] == "error" and refused["code"] == "server_busy", refused
        assert said in refused["message"] and "try again" in refused["message"]
    finally:
        for context in open_sockets:
            context.__exit__(None, None, None)


# -- 22: a recorder that cannot write -----------------------------------------------------------


def test_a_full_database_stalls_the_recorder_healthz_and_players_say_so(
    tmp_path: Path,
) -> None:
    url = f"sqlite:///{tmp_path / 'full.db'}"
    migrate(url)
    settings = load_settings(
        data_dir=tmp_path / "data", database_url=url, secret_key=TEST_SECRET_KEY,
        recorder_stall_s=0.5, play_games_per_participant=3,
    )  # fmt: skip
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").status_code == 200
        token = _token(client)
        second_token = _token(client)
        engine = client.app.state.engine

        def fill(connection: Any, _record: Any) -> None:
            pages = connection.execute("PRAGMA page_count").fetchone()[0]
            connection.execute(f"PRAGMA max_page_count = {pages}")

        event.listen(engine, "connect", fill)
        engine.dispose()  # every new connection finds the file full
        playing, answer = _start(client, token)
        try:
            assert answer["type"] == "episode", answer
            told = _first(playing.socket, "never")
            assert told["code"] == "recording_stalled", told
            health = client.get("/healthz")
            assert health.status_code == 503, health.text
            body = health.json()
            assert body["recorder"] == "stalled" and "full" in body["reason"], body
            late, refused = _start(client, second_token, game="gopher")
            late.__exit__(None, None, None)
            assert refused["code"] == "recording_stalled", refused
        finally:
            event.remove(engine, "connect", fill)
            engine.dispose()
        assert _wait(lambda: client.get("/healthz").status_code == 200, timeout_s=10)
        playing.__exit__(None, None, None)
