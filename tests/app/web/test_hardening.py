"""Hardening of the web service, through the app in-process (SQLite and PostgreSQL): strict
consent, the resume's game check, database-sized integer parameters, the play socket's Origin
rule, the security headers, the SQLite file's mode and the access log's redaction."""

from __future__ import annotations

import asyncio
import json
import logging
import stat
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from starlette.websockets import WebSocketDisconnect

from app.db import make_engine
from app.play.client import PlayClient
from app.settings import Settings, load_settings
from app.web.main import create_app
from tests.conftest import Account, start_server

Login = Callable[[Any, Account], None]


@pytest.mark.parametrize("consent", ["yes", 1, "y", "true", 1.0, None, [True], {"a": True}])
def test_only_a_json_true_is_consent(client: Any, consent: Any) -> None:
    response = client.post("/api/participants", json={"consent": consent})
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "validation_error"
    assert any(detail["loc"][-1] == "consent" for detail in error["details"]), error
    assert "set-cookie" not in response.headers


def test_consent_false_is_still_consent_required_and_true_still_works(client: Any) -> None:
    refused = client.post("/api/participants", json={"consent": False})
    assert refused.status_code == 400
    assert refused.json()["error"]["code"] == "consent_required"
    assert client.post("/api/participants", json={"consent": True}).status_code == 201


def _receive_json(socket: Any, kind: str) -> dict[str, Any]:
    while True:
        message = socket.receive()
        if message.get("text"):
            parsed: dict[str, Any] = json.loads(message["text"])
            if parsed["type"] == kind or parsed["type"] == "error":
                return parsed


def test_an_episode_resumes_only_on_the_socket_of_its_own_game(client: Any) -> None:
    client.post("/api/participants", json={"consent": True})
    with client.websocket_connect("/ws/play/gopher") as socket:
        socket.send_text(json.dumps({"type": "start", "seed": 3}))
        episode = _receive_json(socket, "episode")
        assert episode["type"] == "episode", episode
    with client.websocket_connect("/ws/play/apple") as socket:
        socket.send_text(json.dumps({"type": "resume", "episode": episode["episode"]}))
        error = _receive_json(socket, "episode")
        assert error["type"] == "error" and error["code"] == "wrong_game", error
        assert "gopher" in error["message"]
    # The episode still waits for its own game's socket.
    deadline = time.monotonic() + 5
    while True:
        with client.websocket_connect("/ws/play/gopher") as socket:
            socket.send_text(json.dumps({"type": "resume", "episode": episode["episode"]}))
            resumed = _receive_json(socket, "episode")
            if resumed["type"] == "episode" or time.monotonic() > deadline:
                assert resumed["type"] == "episode", resumed
                assert resumed["episode"] == episode["episode"] and resumed["game"] == "gopher"
                socket.send_text(json.dumps({"type": "stop"}))
                assert _receive_json(socket, "end")["status"] == "abandoned"
                break
        time.sleep(0.05)  # the first socket's drop has not been noticed yet


@pytest.mark.parametrize(
    "query",
    [
        "participant=99999999999999999999999",
        "participant=9223372036854775808",
        "participant=2147483648",  # beyond PostgreSQL's INTEGER, the ids' column type
        "participant=0",
        "participant=-9223372036854775809",
        "participant=1&participant=99999999999999999999999",
    ],
)
def test_an_id_beyond_the_id_columns_range_is_a_422_naming_the_parameter(
    client: Any, experimenter_user: Account, login: Login, query: str
) -> None:
    login(client, experimenter_user)
    response = client.get(f"/api/demos/export?game=apple&{query}")
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "validation_error"
    assert any("participant" in detail["loc"] for detail in error["details"]), error


def test_the_largest_id_that_matches_nothing_is_no_demos(
    client: Any, experimenter_user: Account, login: Login
) -> None:
    login(client, experimenter_user)
    response = client.get("/api/demos/export?game=apple&participant=2147483647")
    assert response.status_code == 404
    assert response.json()["error"]["code"] == "no_demos"


def _socket_answer(client: Any, headers: dict[str, str], path: str = "/ws/play/apple") -> str:
    """`accepted`, or `refused` when the handshake is turned down."""
    try:
        with client.websocket_connect(path, headers=headers) as socket:
            socket.send_text(json.dumps({"type": "stop"}))
            assert _receive_json(socket, "never")["code"] == "no_episode"
            return "accepted"
    except WebSocketDisconnect as refused:
        assert refused.code == 1008 or refused.code == 1000 or refused.code >= 3000, refused
        return "refused"


def test_the_play_socket_refuses_a_foreign_origin(client: Any) -> None:
    # The TestClient talks to host "testserver".
    assert _socket_answer(client, {}) == "accepted"  # no Origin: not a browser
    assert _socket_answer(client, {"origin": "http://testserver"}) == "accepted"
    assert _socket_answer(client, {"origin": "https://testserver"}) == "accepted"
    for origin in (
        "http://evil.example",
        "http://testserver.evil.example",
        "http://testserver:8001",
        "null",
        "",
    ):
        assert _socket_answer(client, {"origin": origin}) == "refused", origin


def test_configured_origins_may_open_the_play_socket(settings: Settings) -> None:
    from fastapi.testclient import TestClient

    configured = load_settings(
        data_dir=settings.data_dir,
        database_url=settings.database_url,
        secret_key="k" * 32,
        allowed_origins="https://study.example.org, https://other.example.org:8443",
    )
    with TestClient(create_app(configured)) as client:
        for origin in ("https://study.example.org", "https://other.example.org:8443"):
            assert _socket_answer(client, {"origin": origin}) == "accepted", origin
        assert _socket_answer(client, {"origin": "https://evil.example"}) == "refused"
        assert _socket_answer(client, {"origin": "http://study.example.org"}) == "refused"


def test_a_bad_allowed_origin_setting_names_the_variable() -> None:
    from app.settings import SettingsError

    with pytest.raises(SettingsError, match="HUMANLIKE_ALLOWED_ORIGINS"):
        load_settings(allowed_origins="study.example.org/path")


SECURITY_HEADERS = {
    "x-frame-options": "DENY",
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
}


@pytest.mark.parametrize(
    "path",
    ["/", "/login", "/play/apple", "/static/play.js", "/healthz", "/api/me", "/nowhere", "/admin"],
)
def test_every_response_carries_the_security_headers(client: Any, path: str) -> None:
    response = client.get(path, follow_redirects=False)
    for name, value in SECURITY_HEADERS.items():
        assert response.headers.get(name) == value, (path, name, response.headers)
    policy = response.headers["content-security-policy"]
    directives = {part.split()[0]: part.split()[1:] for part in policy.split(";") if part.strip()}
    assert directives["frame-ancestors"] == ["'none'"]
    assert directives["script-src"] == ["'self'"]
    assert "'unsafe-inline'" not in policy and "'unsafe-eval'" not in policy
    assert directives["object-src"] == ["'none'"]


def test_a_500_carries_the_security_headers_too(settings: Settings) -> None:
    from fastapi.testclient import TestClient

    from app.web.deps import PUBLIC

    app = create_app(settings)

    @app.get("/boom", dependencies=[PUBLIC])
    def boom() -> None:
        raise RuntimeError("boom")

    with TestClient(app, raise_server_exceptions=False) as client:
        response = client.get("/boom")
    assert response.status_code == 500
    assert response.json()["error"]["code"] == "internal_error"
    for name, value in SECURITY_HEADERS.items():
        assert response.headers.get(name) == value, (name, response.headers)
    assert "frame-ancestors 'none'" in response.headers["content-security-policy"]


def test_no_template_has_an_inline_script_or_style() -> None:
    templates = Path(__file__).resolve().parents[3] / "app" / "web" / "templates"
    for template in templates.rglob("*.html"):
        text = template.read_text()
        for start in range(len(text)):
            if text.startswith("<script", start):
                tag = text[start : text.index(">", start) + 1]
                assert "src=" in tag or 'type="application/json"' in tag, (template, tag)
        assert "<style" not in text, template
        assert " onclick=" not in text and " onload=" not in text, template


def test_the_sqlite_file_is_created_readable_by_its_owner_only(tmp_path: Path) -> None:
    path = tmp_path / "fresh" / "humanlike.db"
    engine = make_engine(f"sqlite:///{path}")
    try:
        with engine.connect() as connection:
            connection.exec_driver_sql("CREATE TABLE t (x INTEGER)")
            connection.commit()
            files = [path, *path.parent.glob("humanlike.db-*")]  # with -wal and -shm
            assert len(files) == 3, files
            for file in files:
                assert stat.S_IMODE(file.stat().st_mode) == 0o600, (file, oct(file.stat().st_mode))
    finally:
        engine.dispose()


SECRETS_URL = (
    "/play/apple?PROLIFIC_PID=pid-secret-1&STUDY_ID=study-secret-2&SESSION_ID=sess-secret-3"
    "&workerId=worker-secret-4&assignmentId=assign-secret-5&hitId=hit-secret-6&keep=visible"
)
SECRETS = [f"secret-{n}" for n in range(1, 7)]


def test_the_access_log_filter_redacts_tokens_and_recruiting_ids() -> None:
    from app.web.logs import RedactSecrets

    record = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5000", "GET", SECRETS_URL + "&token=tok-secret-7", "1.1", 200),
        None,
    )
    assert RedactSecrets().filter(record)
    message = record.getMessage()
    for secret in [*SECRETS, "secret-7"]:
        assert secret not in message, message
    assert "keep=visible" in message and "PROLIFIC_PID=" in message and "/play/apple" in message


def test_a_live_server_logs_no_token_or_recruiting_id(tmp_path: Path) -> None:
    server = start_server(tmp_path / "data")
    try:
        assert httpx.get(server.base_url + SECRETS_URL).status_code == 200
        created = httpx.post(f"{server.base_url}/api/participants", json={"consent": True})
        token = created.json()["token"]

        async def open_and_close() -> None:
            client = await PlayClient.connect(server.base_url, "apple", token)
            await client.close()

        asyncio.run(open_and_close())
        time.sleep(0.3)
        log = server.log()
        assert "GET /play/apple?" in log and "WebSocket /ws/play/apple?" in log, log
        for secret in [*SECRETS, token]:
            assert secret not in log, (secret, log)
    finally:
        server.stop()
