"""The account rules below the login form: who a login belongs to and when it ends, password
changes and deactivation ending every login, the password and e-mail rules, the token check,
and the login throttle's limits. In-process, on SQLite and PostgreSQL."""

from __future__ import annotations

import re
from collections.abc import Iterator
from datetime import timedelta

import pytest
from argon2 import PasswordHasher
from sqlalchemy import Engine, select, update
from sqlalchemy.orm import Session
from starlette.requests import Request

from app.models import LoginSession, Role, User, utcnow
from app.web import security
from app.web.security import (
    MIN_PASSWORD_LENGTH,
    AccountError,
    admin_exists,
    authenticate,
    create_user,
    csrf_token,
    deactivate_user,
    end_logins,
    generate_password,
    hash_token,
    login_user_id,
    normalise_email,
    set_password,
    start_login,
    tokens_match,
    verify_password,
)
from tests.conftest import Account, add_account

DAY_S = 24 * 3600.0


@pytest.fixture
def session(migrated_engine: Engine) -> Iterator[Session]:
    from app.db import make_session_factory

    with make_session_factory(migrated_engine)() as opened:
        yield opened


def user(session: Session, account: Account) -> User:
    return session.get_one(User, account.id)


def ended_by(session: Session, token: str) -> str | None:
    session.expire_all()
    return session.scalar(select(LoginSession.ended_by).where(LoginSession.id == hash_token(token)))


def test_a_login_names_its_user_until_it_expires(session: Session, admin_user: Account) -> None:
    token = start_login(session, user(session, admin_user), max_age_s=DAY_S)
    session.commit()
    assert login_user_id(session, token) == admin_user.id
    assert login_user_id(session, token + "x") is None
    assert login_user_id(session, "") is None
    assert login_user_id(session, None) is None
    row = session.get_one(LoginSession, hash_token(token))
    assert row.id != token  # the cookie's token is not stored, only its hash
    assert row.expires_at - row.created_at == timedelta(seconds=DAY_S)
    assert row.ended_at is None
    session.execute(
        update(LoginSession)
        .where(LoginSession.id == hash_token(token))
        .values(expires_at=utcnow() - timedelta(seconds=1))
    )
    session.commit()
    assert login_user_id(session, token) is None


def test_a_new_login_clears_expired_logins_and_keeps_live_ones(
    session: Session, admin_user: Account, experimenter_user: Account
) -> None:
    expired = start_login(session, user(session, admin_user), max_age_s=DAY_S)
    live = start_login(session, user(session, experimenter_user), max_age_s=DAY_S)
    session.execute(
        update(LoginSession)
        .where(LoginSession.id == hash_token(expired))
        .values(expires_at=utcnow() - timedelta(seconds=1))
    )
    session.commit()
    newest = start_login(session, user(session, admin_user), max_age_s=DAY_S)
    session.commit()
    kept = set(session.scalars(select(LoginSession.id)))
    assert kept == {hash_token(live), hash_token(newest)}
    assert login_user_id(session, live) == experimenter_user.id
    assert login_user_id(session, newest) == admin_user.id


def test_logging_out_ends_that_login_only(session: Session, admin_user: Account) -> None:
    admin = user(session, admin_user)
    this_device, other_device = (start_login(session, admin, DAY_S) for _ in range(2))
    session.commit()
    assert end_logins(session, "logout", token=this_device) == 1
    session.commit()
    assert login_user_id(session, this_device) is None
    assert ended_by(session, this_device) == "logout"
    assert login_user_id(session, other_device) == admin_user.id
    assert end_logins(session, "logout", token=this_device) == 0  # ended already
    with pytest.raises(ValueError, match="user_id or a token"):
        end_logins(session, "logout")


def test_a_password_change_ends_every_login_of_that_account(
    session: Session, admin_user: Account, experimenter_user: Account
) -> None:
    admin = user(session, admin_user)
    logins = [start_login(session, admin, DAY_S) for _ in range(2)]
    someone_else = start_login(session, user(session, experimenter_user), DAY_S)
    session.commit()
    with pytest.raises(AccountError, match="too short"):
        set_password(session, admin, "x" * (MIN_PASSWORD_LENGTH - 1))
    assert all(login_user_id(session, token) == admin_user.id for token in logins)
    new_password = "y" * MIN_PASSWORD_LENGTH  # exactly the shortest allowed
    set_password(session, admin, new_password)
    session.commit()
    assert [login_user_id(session, token) for token in logins] == [None, None]
    assert [ended_by(session, token) for token in logins] == ["password_changed"] * 2
    assert login_user_id(session, someone_else) == experimenter_user.id
    assert authenticate(session, admin_user.email, new_password) is not None
    assert authenticate(session, admin_user.email, admin_user.password) is None


def test_deactivating_an_account_ends_its_logins_and_says_how_many(
    session: Session, admin_user: Account, experimenter_user: Account
) -> None:
    experimenter = user(session, experimenter_user)
    logins = [start_login(session, experimenter, DAY_S) for _ in range(2)]
    admins = start_login(session, user(session, admin_user), DAY_S)
    session.commit()
    assert deactivate_user(session, experimenter) == 2
    session.commit()
    assert not user(session, experimenter_user).active
    assert [ended_by(session, token) for token in logins] == ["deactivated"] * 2
    assert login_user_id(session, admins) == admin_user.id
    assert deactivate_user(session, experimenter) == 0
    assert authenticate(session, experimenter_user.email, experimenter_user.password) is None


def test_authenticate_reads_the_email_as_typed_and_stamps_the_login(
    session: Session, experimenter_user: Account
) -> None:
    assert user(session, experimenter_user).last_login_at is None
    typed = f"  {experimenter_user.email.upper()} "
    found = authenticate(session, typed, experimenter_user.password)
    assert found is not None and found.id == experimenter_user.id
    assert found.last_login_at is not None
    assert authenticate(session, "nobody@example.org", experimenter_user.password) is None
    assert authenticate(session, experimenter_user.email, experimenter_user.password + "x") is None


def test_a_hash_made_with_weaker_parameters_is_upgraded_at_login(
    session: Session, admin_user: Account, monkeypatch: pytest.MonkeyPatch
) -> None:
    before = user(session, admin_user).password_hash
    stronger = PasswordHasher(time_cost=2, memory_cost=128, parallelism=1)
    monkeypatch.setattr(security, "password_hasher", stronger)
    assert authenticate(session, admin_user.email, admin_user.password) is not None
    after = user(session, admin_user).password_hash
    assert after != before
    assert not stronger.check_needs_rehash(after)
    assert verify_password(after, admin_user.password)
    # Once upgraded, a login leaves the hash alone.
    assert authenticate(session, admin_user.email, admin_user.password) is not None
    assert user(session, admin_user).password_hash == after


def test_admin_exists_only_once_an_admin_account_does(
    session: Session, migrated_engine: Engine
) -> None:
    assert not admin_exists(session)
    add_account(migrated_engine, "staff@example.org", Role.EXPERIMENTER)
    assert not admin_exists(session)
    add_account(migrated_engine, "boss@example.org", Role.ADMIN)
    assert admin_exists(session)


def test_a_generated_password_is_long_enough_and_fresh_each_time(session: Session) -> None:
    passwords = {generate_password() for _ in range(20)}
    assert len(passwords) == 20
    assert min(len(password) for password in passwords) >= MIN_PASSWORD_LENGTH
    # 12 random bytes, URL-safe: 96 bits in 16 characters one can type.
    assert {len(password) for password in passwords} == {16}
    assert all(re.fullmatch(r"[A-Za-z0-9_-]{16}", password) for password in passwords)
    create_user(session, "new@example.org", passwords.pop(), Role.EXPERIMENTER)


def test_the_shortest_password_allowed_is_the_minimum_length(session: Session) -> None:
    with pytest.raises(AccountError, match=f"at least {MIN_PASSWORD_LENGTH} characters"):
        create_user(session, "a@example.org", "p" * (MIN_PASSWORD_LENGTH - 1), Role.ADMIN)
    create_user(session, "a@example.org", "p" * MIN_PASSWORD_LENGTH, Role.ADMIN)


@pytest.mark.parametrize("email", ["plain", "@example.org", "a@", "a b@example.org", "a@b@c"])
def test_an_address_without_one_at_and_no_spaces_is_refused(email: str) -> None:
    with pytest.raises(AccountError, match="not an e-mail address"):
        normalise_email(email)


def test_an_address_is_stored_trimmed_and_lower_case() -> None:
    assert normalise_email("  Ada@Example.ORG\n") == "ada@example.org"


def test_tokens_match_only_when_both_are_given_and_equal() -> None:
    assert tokens_match("abc", "abc")
    assert not tokens_match("abc", "abd")
    assert not tokens_match("abc", "ab")
    assert not tokens_match("", "")
    assert not tokens_match(None, None)
    assert not tokens_match("abc", None)
    assert not tokens_match(None, "abc")


def test_a_sessions_csrf_token_is_made_once_and_kept() -> None:
    request = Request({"type": "http", "session": {}})
    first = csrf_token(request)
    assert len(first) >= 32 and request.session["csrf"] == first
    assert csrf_token(request) == first
    request.session["csrf"] = "kept"
    assert csrf_token(request) == "kept"


def test_a_new_token_is_32_random_bytes_url_safe() -> None:
    tokens = {security.new_token() for _ in range(20)}
    assert len(tokens) == 20
    assert all(re.fullmatch(r"[A-Za-z0-9_-]{43}", token) for token in tokens)


def test_a_created_account_is_active(session: Session) -> None:
    user = create_user(session, "active@example.org", "a long password", Role.EXPERIMENTER)
    session.commit()
    session.expire_all()
    assert session.get_one(User, user.id).active is True
