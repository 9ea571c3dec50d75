"""The abuse the HTTP side holds, in-process (SQLite and PostgreSQL): request body limits (also
streamed, without Content-Length, against a real server), new participants per address, failed
logins per address, bounded concurrent password hashes, and server-side logins that logout,
deactivation and a password change end."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from argon2 import PasswordHasher
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from app import cli
from app.db import make_session_factory
from app.models import Role, User
from app.settings import Settings, load_settings
from app.web import security
from app.web.main import create_app
from tests.conftest import TEST_SECRET_KEY, Account, form_csrf_token, log_in


def _settings(db_url: str, tmp_path: Path, **overrides: Any) -> Settings:
    return load_settings(
        data_dir=tmp_path / "data", database_url=db_url, secret_key=TEST_SECRET_KEY, **overrides
    )


@pytest.fixture
def make_client(migrated_engine: Engine, db_url: str, tmp_path: Path) -> Iterator[Any]:
    clients: list[TestClient] = []

    def make(**overrides: Any) -> TestClient:
        client = TestClient(create_app(_settings(db_url, tmp_path, **overrides)))
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.__exit__(None, None, None)


# -- 6: request bodies ---------------------------------------------------------------------------


def test_a_json_body_over_the_limit_is_refused_413_payload_too_large(client: Any) -> None:
    padded = b'{"consent": true' + b" " * (200 * 1024) + b"}"
    response = client.post(
        "/api/participants", content=padded, headers={"content-type": "application/json"}
    )
    assert response.status_code == 413, response.text
    assert response.json()["error"]["code"] == "payload_too_large"
    assert "set-cookie" not in response.headers
    # A body within the limit still works.
    small = b'{"consent": true' + b" " * 1000 + b"}"
    ok = client.post(
        "/api/participants", content=small, headers={"content-type": "application/json"}
    )
    assert ok.status_code == 201, ok.text


def test_the_limit_is_a_setting_and_the_jobs_route_takes_more(make_client: Any) -> None:
    client = make_client(max_body_bytes=2048)
    body = b'{"consent": true' + b" " * 4096 + b"}"
    refused = client.post(
        "/api/participants", content=body, headers={"content-type": "application/json"}
    )
    assert refused.status_code == 413
    # POST /api/jobs reads up to HUMANLIKE_MAX_JOB_BODY_BYTES (1 MiB): 200 KB gets as far as
    # the login check; 2 MB does not.
    jobs_body = b'{"kind": "sleep"' + b" " * (200 * 1024) + b"}"
    headers = {"content-type": "application/json"}
    assert client.post("/api/jobs", content=jobs_body, headers=headers).status_code == 401
    huge = b'{"kind": "sleep"' + b" " * (2 * 1024 * 1024) + b"}"
    too_big = client.post("/api/jobs", content=huge, headers=headers)
    assert too_big.status_code == 413
    assert too_big.json()["error"]["code"] == "payload_too_large"


def test_a_chunked_body_is_cut_off_at_the_limit_while_it_streams(client: Any) -> None:
    sent = 0

    def chunks() -> Iterator[bytes]:
        nonlocal sent
        yield b'{"consent": true'
        for _ in range(64):  # 4 MiB of padding, 64 KiB a chunk
            sent += 65536
            yield b" " * 65536
        yield b"}"

    response = client.post(
        "/api/participants", content=chunks(), headers={"content-type": "application/json"}
    )
    assert response.status_code == 413, response.text
    assert response.json()["error"]["code"] == "payload_too_large"


def test_a_real_server_answers_a_chunked_flood_413_before_it_ends(live_server: Any) -> None:
    host, port = live_server.base_url.removeprefix("http://").split(":")
    sent = 0
    stop = threading.Event()
    with socket.create_connection((host, int(port))) as sock:
        sock.sendall(
            b"POST /api/participants HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Transfer-Encoding: chunked\r\n\r\n"
        )
        chunk = b" " * 32768
        framed = f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n"

        def send_forever() -> None:  # 64 MiB unless the server stops reading
            nonlocal sent
            try:
                while sent < 64 * 1024 * 1024 and not stop.is_set():
                    sock.sendall(framed)
                    sent += len(chunk)
            except OSError:
                pass

        sender = threading.Thread(target=send_forever, daemon=True)
        sender.start()
        sock.settimeout(10)
        answer = b""
        try:
            while b"\r\n\r\n" not in answer:
                data = sock.recv(65536)
                if not data:
                    break
                answer += data
        finally:
            stop.set()
            sent_when_answered = sent
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sender.join(5)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert sent_when_answered < 16 * 1024 * 1024, f"{sent_when_answered} bytes sent first"


# -- 9: new participants per address ------------------------------------------------------------


def test_new_participants_are_limited_per_address_429_with_retry_after(
    make_client: Any,
) -> None:
    client = make_client(participants_per_window=3, participants_window_s=60)
    for _ in range(3):
        assert client.post("/api/participants", json={"consent": True}).status_code == 201
    refused = client.post("/api/participants", json={"consent": True})
    assert refused.status_code == 429, refused.text
    assert refused.json()["error"]["code"] == "rate_limited"
    assert 1 <= int(refused.headers["retry-after"]) <= 60


def test_the_default_participant_limit_stops_a_flood(client: Any) -> None:
    codes = [
        client.post("/api/participants", json={"consent": True}).status_code for _ in range(60)
    ]
    assert codes.count(201) == Settings().participants_per_window
    assert set(codes) == {201, 429}


# -- 11: login floods ----------------------------------------------------------------------------


def _login(client: Any, email: str, password: str, token: str) -> Any:
    return client.post(
        "/login",
        data={"email": email, "password": password, "csrf_token": token},
        follow_redirects=False,
    )


def test_failed_logins_are_limited_per_address_whatever_the_email(make_client: Any) -> None:
    client = make_client(login_failures_per_address=4, login_attempts_per_window=5)
    token = form_csrf_token(client.get("/login").text)
    for number in range(4):
        assert _login(client, f"nobody{number}@example.org", "wrong-pw", token).status_code == 400
    refused = _login(client, "someone-else@example.org", "wrong-pw", token)
    assert refused.status_code == 429, refused.text
    assert int(refused.headers["retry-after"]) >= 1


class _SlowCountingHasher(PasswordHasher):
    """argon2 at minimal cost, but every verify takes 0.3 s and the most at once is counted."""

    def __init__(self) -> None:
        super().__init__(time_cost=1, memory_cost=64, parallelism=1)
        self.running = 0
        self.most = 0
        self.lock = threading.Lock()

    def verify(self, hash: Any, password: Any) -> bool:  # noqa: A002 (argon2's own name)
        with self.lock:
            self.running += 1
            self.most = max(self.most, self.running)
        try:
            time.sleep(0.3)
            return super().verify(hash, password)
        finally:
            with self.lock:
                self.running -= 1


def test_concurrent_password_hashes_are_bounded_and_the_excess_is_503(
    make_client: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    hasher = _SlowCountingHasher()
    monkeypatch.setattr(security, "password_hasher", hasher)
    security._dummy_hash.cache_clear()
    client = make_client(password_hash_concurrency=2, password_hash_wait_s=0.5)
    token = form_csrf_token(client.get("/login").text)
    codes: list[int] = []
    retry_after: list[str] = []

    def attempt(number: int) -> None:
        response = _login(client, f"flood{number}@example.org", "wrong-pw", token)
        codes.append(response.status_code)
        if response.status_code == 503:
            assert response.json()["error"]["code"] == "server_busy"
            retry_after.append(response.headers["retry-after"])

    threads = [threading.Thread(target=attempt, args=(n,)) for n in range(12)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    security._dummy_hash.cache_clear()
    assert hasher.most <= 2, f"{hasher.most} password hashes ran at once"
    assert 503 in codes and 400 in codes, codes
    assert retry_after and all(value.isdigit() for value in retry_after)


# -- 10: server-side logins ----------------------------------------------------------------------


def _cookie(client: Any) -> str:
    value = client.cookies.get("humanlike_session")
    assert value
    return str(value)


def test_a_cookie_copied_before_logout_stops_working(
    client: Any, experimenter_user: Account
) -> None:
    log_in(client, experimenter_user)
    copied = _cookie(client)
    assert client.post("/logout", follow_redirects=False).status_code == 303
    client.cookies.clear()
    client.cookies.set("humanlike_session", copied)
    assert client.get("/api/me").status_code == 401


def test_deactivating_an_account_ends_its_logins_even_once_it_is_active_again(
    make_client: Any, migrated_engine: Engine, admin_user: Account, experimenter_user: Account
) -> None:
    staff, admin = make_client(), make_client()
    log_in(staff, experimenter_user)
    log_in(admin, admin_user)
    page = admin.get("/admin/users")
    assert f"/admin/users/{experimenter_user.id}/deactivate" in page.text
    assert f"/admin/users/{admin_user.id}/deactivate" not in page.text  # not oneself
    where = f"/admin/users/{experimenter_user.id}"
    # Without the confirmation the form asks for it and changes nothing.
    asked = admin.post(f"{where}/deactivate", follow_redirects=False)
    assert asked.status_code == 200 and 'id="confirm-deactivate"' in asked.text
    assert experimenter_user.email in asked.text and 'name="confirm" value="yes"' in asked.text
    assert staff.get("/api/me").status_code == 200
    answer = admin.post(f"{where}/deactivate", data={"confirm": "yes"}, follow_redirects=False)
    assert answer.status_code == 303, answer.text
    assert staff.get("/api/me").status_code == 401
    assert f"{where}/activate" in admin.get("/admin/users").text
    reactivated = admin.post(f"{where}/activate", follow_redirects=False)
    assert reactivated.status_code == 303, reactivated.text
    with make_session_factory(migrated_engine)() as session:
        assert session.get_one(User, experimenter_user.id).active is True
    assert staff.get("/api/me").status_code == 401  # reactivated: the old cookie still ends
    log_in(make_client(), experimenter_user)  # a fresh login works again
    refused = admin.post(f"/admin/users/{admin_user.id}/deactivate", data={"confirm": "yes"})
    assert refused.status_code == 400


def test_the_cli_deactivates_and_changes_passwords_ending_logins(
    make_client: Any,
    migrated_engine: Engine,
    db_url: str,
    experimenter_user: Account,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", db_url)
    staff = make_client()
    log_in(staff, experimenter_user)
    monkeypatch.setenv("HUMANLIKE_USER_PASSWORD", "a-new-password-1")
    assert cli.main(["users", "set-password", experimenter_user.email]) == 0
    assert staff.get("/api/me").status_code == 401
    renewed = Account(
        experimenter_user.id, experimenter_user.email, "a-new-password-1", Role.EXPERIMENTER
    )
    log_in(staff, renewed)
    assert staff.get("/api/me").status_code == 200
    assert cli.main(["users", "deactivate", experimenter_user.email]) == 0
    assert staff.get("/api/me").status_code == 401
    from app.models import LoginSession

    with make_session_factory(migrated_engine)() as session:
        reasons = set(session.scalars(select(LoginSession.ended_by)).all())
    assert reasons == {"password_changed", "deactivated"}
    assert cli.main(["users", "deactivate", "nobody@example.org"]) == 1
    # Reactivated and given another role: the account logs in again, with that role.
    assert cli.main(["users", "activate", experimenter_user.email]) == 0
    assert cli.main(["users", "set-role", experimenter_user.email, "--role", "admin"]) == 0
    log_in(staff, renewed)
    assert staff.get("/api/me").json()["role"] == "admin"
    # The one active admin keeps the role: nobody could administer the accounts then.
    assert cli.main(["users", "set-role", experimenter_user.email, "--role", "experimenter"]) == 1
    assert staff.get("/api/me").json()["role"] == "admin"
    assert cli.main(["users", "activate", "nobody@example.org"]) == 1
