"""Accounts: argon2 hashes, the login form, the session cookie, CSRF, and login rate limiting."""

from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from app.db import make_engine, make_session_factory
from app.jobs.queue import enqueue
from app.models import AuditLog, Role, User
from app.tasks import KINDS
from app.web.main import SESSION_COOKIE
from app.web.security import (
    AccountError,
    create_user,
    hash_password,
    set_role,
    verify_password,
)
from tests.conftest import Account, LiveServer, add_account, form_csrf_token

Login = Callable[[TestClient, Account], None]


def post_login(client: TestClient, email: str, password: str, **extra: str) -> Any:
    token = form_csrf_token(client.get("/login").text)
    form = {"email": email, "password": password, "csrf_token": token, **extra}
    return client.post("/login", data=form, follow_redirects=False)


def test_passwords_are_stored_as_argon2id_hashes(
    migrated_engine: Engine, admin_user: Account
) -> None:
    with make_session_factory(migrated_engine)() as session:
        stored = session.scalars(select(User.password_hash)).one()
    assert stored.startswith("$argon2id$")
    assert admin_user.password not in stored
    assert verify_password(stored, admin_user.password)
    assert not verify_password(stored, admin_user.password + "x")
    assert hash_password("same") != hash_password("same")  # salted


def test_create_user_rejects_bad_input(migrated_engine: Engine, admin_user: Account) -> None:
    with make_session_factory(migrated_engine)() as session:
        with pytest.raises(AccountError, match="e-mail"):
            create_user(session, "not-an-address", "long enough", "admin")
        with pytest.raises(AccountError) as unknown_role:
            create_user(session, "a@b.org", "long enough", "superuser")
        assert str(unknown_role.value) == (
            "unknown role 'superuser': choose one of admin, experimenter"
        )
        with pytest.raises(AccountError, match="too short"):
            create_user(session, "a@b.org", "short", "admin")
        with pytest.raises(AccountError, match="already exists"):
            create_user(session, admin_user.email.upper(), "long enough", "admin")


def test_login_sets_a_signed_httponly_samesite_cookie(
    client: TestClient, admin_user: Account, migrated_engine: Engine
) -> None:
    response = post_login(client, admin_user.email, admin_user.password)
    assert response.status_code == 303
    assert response.headers["location"] == "/admin"
    cookie = next(
        header
        for header in response.headers.get_list("set-cookie")
        if header.startswith(f"{SESSION_COOKIE}=")
    )
    attributes = {part.strip().lower() for part in cookie.split(";")}
    assert "httponly" in attributes
    assert "samesite=lax" in attributes
    me = client.get("/api/me").json()
    assert (me["email"], me["role"]) == (admin_user.email, "admin")
    with make_session_factory(migrated_engine)() as session:
        user = session.scalars(select(User)).one()
        assert user.last_login_at is not None
        assert session.scalars(select(AuditLog.action)).all() == ["login"]


def test_a_tampered_session_cookie_is_not_a_login(client: TestClient, admin_user: Account) -> None:
    post_login(client, admin_user.email, admin_user.password)
    value = client.cookies[SESSION_COOKIE]
    # Replaced, not set beside it: a cookie set without the server's domain is a second cookie
    # of that name, and the client would send both.
    client.cookies.delete(SESSION_COOKIE)
    client.cookies.set(SESSION_COOKIE, value[:-4] + ("AAAA" if value[-4:] != "AAAA" else "BBBB"))
    assert client.get("/api/me").status_code == 401


@pytest.mark.parametrize("wrong", ["password", "email"])
def test_wrong_credentials_are_refused_alike(
    client: TestClient, admin_user: Account, wrong: str
) -> None:
    email = "nobody@example.org" if wrong == "email" else admin_user.email
    password = "wrong password" if wrong == "password" else admin_user.password
    response = post_login(client, email, password)
    assert response.status_code == 400
    assert "Wrong e-mail or password" in response.text
    assert client.get("/api/me").status_code == 401


def test_an_inactive_account_cannot_log_in(
    client: TestClient, admin_user: Account, migrated_engine: Engine
) -> None:
    with make_session_factory(migrated_engine)() as session:
        session.get_one(User, admin_user.id).active = False
        session.commit()
    assert post_login(client, admin_user.email, admin_user.password).status_code == 400


def test_deactivating_an_account_ends_its_sessions(
    client: TestClient, admin_user: Account, migrated_engine: Engine, login: Login
) -> None:
    login(client, admin_user)
    with make_session_factory(migrated_engine)() as session:
        session.get_one(User, admin_user.id).active = False
        session.commit()
    assert client.get("/api/me").status_code == 401


def test_login_needs_the_csrf_token_of_the_session(client: TestClient, admin_user: Account) -> None:
    form = {"email": admin_user.email, "password": admin_user.password}
    assert client.post("/login", data=form).json()["error"]["code"] == "csrf_failed"
    other = TestClient(client.app)
    foreign_token = form_csrf_token(other.get("/login").text)
    client.get("/login")
    response = client.post("/login", data={**form, "csrf_token": foreign_token})
    assert response.status_code == 403


def test_login_starts_a_fresh_session_with_a_new_csrf_token(
    client: TestClient, admin_user: Account
) -> None:
    before = form_csrf_token(client.get("/login").text)
    post_login(client, admin_user.email, admin_user.password)
    assert client.get("/api/me").json()["csrf_token"] != before


@pytest.mark.parametrize(
    ("next_url", "landing"),
    [("/admin/users", "/admin/users"), ("//evil.example/", "/admin"), ("https://x.y/", "/admin")],
)
def test_login_redirects_only_to_local_paths(
    client: TestClient, admin_user: Account, next_url: str, landing: str
) -> None:
    response = post_login(client, admin_user.email, admin_user.password, next=next_url)
    assert response.headers["location"] == landing


def test_failed_logins_are_rate_limited_per_address_and_email(
    client: TestClient, admin_user: Account, experimenter_user: Account
) -> None:
    limit = client.app.state.settings.login_attempts_per_window
    for _ in range(limit):
        assert post_login(client, admin_user.email, "wrong password").status_code == 400
    limited = post_login(client, admin_user.email, admin_user.password)
    assert limited.status_code == 429
    assert limited.json()["error"]["code"] == "rate_limited"
    assert int(limited.headers["retry-after"]) > 0
    # Another account from the same address is not locked out by these failures.
    assert (
        post_login(client, experimenter_user.email, experimenter_user.password).status_code == 303
    )


def test_logout_needs_csrf_and_ends_the_session(
    client: TestClient, admin_user: Account, login: Login
) -> None:
    login(client, admin_user)
    token = client.headers.pop("X-CSRF-Token")
    assert client.post("/logout").status_code == 403
    assert client.get("/api/me").status_code == 200
    response = client.post("/logout", data={"csrf_token": token}, follow_redirects=False)
    assert response.status_code == 303
    assert client.get("/api/me").status_code == 401


def test_a_logged_in_session_refuses_a_wrong_or_foreign_csrf_token(
    client: TestClient, admin_user: Account, experimenter_user: Account, login: Login
) -> None:
    login(client, admin_user)
    token = client.headers.pop("X-CSRF-Token")
    other = TestClient(client.app)
    login(other, experimenter_user)
    foreign = other.headers["X-CSRF-Token"]
    assert foreign != token
    form = {"email": "wrong@example.org", "role": "experimenter", "password": "a long password"}
    for bad in ("x", token[:-1], token + "x", foreign):
        as_field = client.post("/admin/users", data={**form, "csrf_token": bad})
        as_header = client.post("/admin/users", data=form, headers={"X-CSRF-Token": bad})
        for response in (as_field, as_header):
            assert response.status_code == 403, (bad, response.text)
            assert response.json()["error"]["code"] == "csrf_failed"
    assert "wrong@example.org" not in client.get("/admin/users").text
    logged_out = client.post("/logout", headers={"X-CSRF-Token": foreign})
    assert logged_out.status_code == 403
    assert client.get("/api/me").status_code == 200
    right = client.post("/admin/users", data=form, headers={"X-CSRF-Token": token})
    assert right.status_code in (200, 303), right.text
    assert "wrong@example.org" in client.get("/admin/users").text


def test_a_csrf_token_sent_as_a_file_is_refused_not_an_error(
    client: TestClient, admin_user: Account, login: Login
) -> None:
    login(client, admin_user)
    token = client.headers.pop("X-CSRF-Token")
    form = {"email": "file@example.org", "role": "experimenter", "password": "a long password"}
    response = client.post(
        "/admin/users", data=form, files={"csrf_token": ("token.txt", token.encode(), "text/plain")}
    )
    assert response.status_code == 403, response.text
    assert response.json()["error"]["code"] == "csrf_failed"
    assert "file@example.org" not in client.get("/admin/users").text


def test_a_stranger_is_refused_401_not_authenticated_over_http_and_1008_over_a_socket() -> None:
    from starlette.exceptions import WebSocketException
    from starlette.requests import Request
    from starlette.websockets import WebSocket

    from app.web.deps import get_current_user
    from app.web.errors import ApiError

    request = Request({"type": "http", "method": "GET", "path": "/", "headers": []})
    with pytest.raises(ApiError) as http_refusal:
        get_current_user(request, None, None)
    assert (http_refusal.value.status_code, http_refusal.value.code) == (401, "not_authenticated")
    assert http_refusal.value.detail == "log in first"

    async def receive() -> dict[str, str]:
        return {"type": "websocket.disconnect"}

    async def send(message: object) -> None:
        return None

    socket = WebSocket({"type": "websocket", "path": "/ws", "headers": []}, receive, send)
    with pytest.raises(WebSocketException) as socket_refusal:
        get_current_user(socket, None, None)
    assert (socket_refusal.value.code, socket_refusal.value.reason) == (1008, "not_authenticated")


def test_admin_adds_a_user_through_the_form(
    client: TestClient, admin_user: Account, login: Login, migrated_engine: Engine
) -> None:
    login(client, admin_user)
    token = client.headers.pop("X-CSRF-Token")
    form = {"email": "New@Example.org", "role": "experimenter", "password": "a long password"}
    assert client.post("/admin/users", data=form).json()["error"]["code"] == "csrf_failed"
    added = client.post("/admin/users", data={**form, "csrf_token": token}, follow_redirects=False)
    assert added.status_code == 303
    assert "new@example.org" in client.get("/admin/users").text
    again = client.post("/admin/users", data={**form, "csrf_token": token})
    assert again.status_code == 409
    short = {**form, "email": "b@example.org", "password": "short", "csrf_token": token}
    assert client.post("/admin/users", data=short).status_code == 400

    fresh = TestClient(client.app)
    assert post_login(fresh, "new@example.org", "a long password").headers["location"] == (
        "/experimenter"
    )


def test_admin_changes_a_role_but_not_their_own_nor_away_the_last_admin(
    client: TestClient,
    admin_user: Account,
    experimenter_user: Account,
    login: Login,
    migrated_engine: Engine,
) -> None:
    login(client, admin_user)
    staff = TestClient(client.app)
    login(staff, experimenter_user)
    assert staff.get("/admin/users").status_code == 403
    demote = {"role": "experimenter"}
    assert staff.post(f"/admin/users/{admin_user.id}/role", data=demote).status_code == 403
    page = client.get("/admin/users").text
    assert f'action="/admin/users/{experimenter_user.id}/role"' in page
    assert f'action="/admin/users/{admin_user.id}/role"' not in page  # not one's own
    where = f"/admin/users/{experimenter_user.id}/role"
    changed = client.post(where, data={"role": "admin"}, follow_redirects=False)
    assert changed.status_code == 303, changed.text
    assert staff.get("/api/me").json()["role"] == "admin"  # at once, the same login
    assert staff.get("/admin/users").status_code == 200
    assert client.post(where, data={"role": "nobody"}).status_code == 422
    own = client.post(f"/admin/users/{admin_user.id}/role", data={"role": "experimenter"})
    assert own.status_code == 400 and "your own role" in own.json()["error"]["message"]
    assert client.post(where, data=demote, follow_redirects=False).status_code == 303
    with make_session_factory(migrated_engine)() as session:
        assert session.get_one(User, experimenter_user.id).role == Role.EXPERIMENTER
        actions = session.scalars(select(AuditLog.action).where(AuditLog.action == "user.role"))
        assert len(actions.all()) == 2
        # The last active admin keeps the role: no account could administer the others.
        with pytest.raises(AccountError, match="last active admin"):
            set_role(session, session.get_one(User, admin_user.id), Role.EXPERIMENTER)


def test_landing_pages_show_who_is_logged_in(
    client: TestClient,
    admin_user: Account,
    experimenter_user: Account,
    login: Login,
    migrated_engine: Engine,
) -> None:
    login(client, experimenter_user)
    page = client.get("/experimenter")
    assert page.status_code == 200
    assert experimenter_user.email in page.text
    assert client.get("/admin").status_code == 403

    with make_session_factory(migrated_engine)() as session:
        enqueue(session, KINDS["noop"])
        enqueue(session, KINDS["noop"])
        session.commit()
    admin = TestClient(client.app)
    login(admin, admin_user)
    admin_page = admin.get("/admin").text
    assert admin_user.email in admin_page
    assert "<td>queued</td><td>2</td>" in admin_page
    assert admin.get("/experimenter").status_code == 200


def test_logging_in_with_a_real_browser(live_server: LiveServer, page: Any) -> None:
    engine = make_engine(live_server.database_url)
    try:
        account = add_account(engine, "browser@example.org", Role.EXPERIMENTER)
    finally:
        engine.dispose()
    page.goto(f"{live_server.base_url}/experimenter")
    assert page.url.startswith(f"{live_server.base_url}/login?next=")
    page.fill("input[name=email]", account.email)
    page.fill("input[name=password]", account.password)
    page.click("button[type=submit]")
    page.wait_for_url(f"{live_server.base_url}/experimenter")
    assert page.locator(".current-user").inner_text() == account.email
    # The session cookie is HttpOnly: page scripts cannot read it.
    assert SESSION_COOKIE not in page.evaluate("document.cookie")
    page.click(".logout button")
    page.wait_for_url(f"{live_server.base_url}/login")
    page.goto(f"{live_server.base_url}/experimenter")
    assert "/login?next=" in page.url
