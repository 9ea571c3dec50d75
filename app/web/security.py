"""Accounts and secrets: password hashing, account creation, tokens, logins and CSRF.

- Passwords: argon2id through argon2-cffi's `PasswordHasher` (its defaults follow RFC 9106);
  `password_hasher` is module state so the test suite can swap in a cheap one.
- Participant bearer tokens (`?token=` clients): random, handed out once, stored as SHA-256.
- CSRF: one random token per session (`request.session["csrf"]`), required on every
  state-changing request of a logged-in session, as the `csrf_token` form field or the
  `X-CSRF-Token` header (checked by `app.web.deps`).
- Logins are server-side (`login_sessions`): the cookie carries a random token, and a request
  is logged in only while its row is live (`start_login`, `login_user_id`); `end_logins` ends
  one (logout) or all of a user's (`deactivate_user`, `set_password`), so a copied cookie stops
  working then.
- Failed logins are throttled per (client address, e-mail) and per address by the sliding-window
  limiters of `app.web.limits`.
"""

from __future__ import annotations

import hashlib
import re
import secrets
from datetime import timedelta
from functools import lru_cache

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from app.db import updated_rows
from app.models import LoginSession, Role, User, utcnow

MIN_PASSWORD_LENGTH = 8
EMAIL_PATTERN = re.compile(r"^[^@\s]+@[^@\s]+$")

password_hasher = PasswordHasher()


@lru_cache(maxsize=1)
def _dummy_hash() -> str:
    """Verified against when the e-mail is unknown, so a login takes as long either way."""
    return password_hasher.hash("not a password of anyone")


class AccountError(ValueError):
    """An account cannot be created as asked (bad e-mail, unknown role, short password)."""


class DuplicateAccountError(AccountError):
    """An account with that e-mail exists already."""


def hash_password(password: str) -> str:
    return password_hasher.hash(password)


def verify_password(password_hash: str, password: str) -> bool:
    try:
        return password_hasher.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def generate_password() -> str:
    return secrets.token_urlsafe(12)


def new_token() -> str:
    """An unguessable URL-safe token (participant tokens, CSRF tokens, clip tokens)."""
    return secrets.token_urlsafe(32)


def csrf_token(connection: HTTPConnection) -> str:
    """The session's CSRF token, created on first use."""
    token = connection.session.get("csrf")
    if not token:
        token = new_token()
        connection.session["csrf"] = token
    return token


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def tokens_match(expected: str | None, given: str | None) -> bool:
    if not expected or not given:
        return False
    return secrets.compare_digest(expected.encode(), given.encode())


def normalise_email(email: str) -> str:
    email = email.strip().lower()
    if not EMAIL_PATTERN.match(email):
        raise AccountError(f"not an e-mail address: {email!r}")
    return email


def create_user(session: Session, email: str, password: str, role: Role | str) -> User:
    """Add an account (the caller commits). Raises `AccountError` naming the problem."""
    email = normalise_email(email)
    try:
        role = Role(role)
    except ValueError:
        choices = ", ".join(r.value for r in Role)
        raise AccountError(f"unknown role {role!r}: choose one of {choices}") from None
    if len(password) < MIN_PASSWORD_LENGTH:
        raise AccountError(f"password too short: at least {MIN_PASSWORD_LENGTH} characters")
    if session.scalar(select(User.id).where(User.email == email)) is not None:
        raise DuplicateAccountError(f"an account for {email} already exists")
    user = User(email=email, password_hash=hash_password(password), role=role)  # active by default
    session.add(user)
    session.flush()
    return user


def authenticate(session: Session, email: str, password: str) -> User | None:
    """The active user with this e-mail and password, else None (in constant-ish time)."""
    user = session.scalar(select(User).where(User.email == email.strip().lower()))
    if user is None:
        verify_password(_dummy_hash(), password)
        return None
    if not verify_password(user.password_hash, password) or not user.active:
        return None
    if password_hasher.check_needs_rehash(user.password_hash):
        user.password_hash = hash_password(password)
    user.last_login_at = utcnow()
    return user


def start_login(session: Session, user: User, max_age_s: float) -> str:
    """A new server-side login of `user` (the caller commits); the token for the cookie."""
    now = utcnow()
    session.execute(delete(LoginSession).where(LoginSession.expires_at < now))
    token = new_token()
    session.add(
        LoginSession(
            id=hash_token(token),
            user_id=user.id,
            created_at=now,
            expires_at=now + timedelta(seconds=max_age_s),
        )
    )
    return token


def login_user_id(session: Session, token: str | None) -> int | None:
    """The user of the live login `token` names (not ended, not expired), else None."""
    if not token:
        return None
    login = session.get(LoginSession, hash_token(token))
    if login is None or login.ended_at is not None or login.expires_at <= utcnow():
        return None
    return login.user_id


def end_logins(
    session: Session, reason: str, *, user_id: int | None = None, token: str | None = None
) -> int:
    """End the live logins of a user (every copy of every cookie), or the one `token` names;
    how many ended (the caller commits)."""
    query = update(LoginSession).where(LoginSession.ended_at.is_(None))
    if token is not None:
        query = query.where(LoginSession.id == hash_token(token))
    elif user_id is not None:
        query = query.where(LoginSession.user_id == user_id)
    else:
        raise ValueError("end_logins needs a user_id or a token")
    return updated_rows(session.execute(query.values(ended_at=utcnow(), ended_by=reason)))


def set_password(session: Session, user: User, password: str) -> None:
    """Change a password; every login of the account ends (the caller commits)."""
    if len(password) < MIN_PASSWORD_LENGTH:
        raise AccountError(f"password too short: at least {MIN_PASSWORD_LENGTH} characters")
    user.password_hash = hash_password(password)
    end_logins(session, "password_changed", user_id=user.id)


def deactivate_user(session: Session, user: User) -> int:
    """Deactivate an account and end its logins; how many ended (the caller commits)."""
    user.active = False
    return end_logins(session, "deactivated", user_id=user.id)


def activate_user(user: User) -> None:
    """Let a deactivated account log in again (the caller commits). Its old logins stay ended:
    it logs in afresh."""
    user.active = True


def set_role(session: Session, user: User, role: Role | str) -> None:
    """Give an account another role (the caller commits); it applies to the account's live
    logins at once, since each request reads the role. `AccountError` for an unknown role, and
    for taking the role away from the last active admin (nobody could administer then)."""
    try:
        role = Role(role)
    except ValueError:
        choices = ", ".join(r.value for r in Role)
        raise AccountError(f"unknown role {role!r}: choose one of {choices}") from None
    if user.role == Role.ADMIN and role != Role.ADMIN and user.active:
        admins = session.scalar(
            select(func.count())
            .select_from(User)
            .where(User.role == Role.ADMIN, User.active.is_(True), User.id != user.id)
        )
        if not admins:
            raise AccountError(f"{user.email} is the last active admin and keeps the role")
    user.role = role


def admin_exists(session: Session) -> bool:
    count = session.scalar(select(func.count()).select_from(User).where(User.role == Role.ADMIN))
    return bool(count)
