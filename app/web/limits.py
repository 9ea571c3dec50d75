"""Limits on what one client may make the web process do: request bodies, per-address rates,
concurrent password hashes, and the client address they are all keyed on.

- `BodyLimit` (ASGI middleware, outside everything): every HTTP request body is at most
  `HUMANLIKE_MAX_BODY_BYTES` (64 KiB), `POST /api/jobs` at most `HUMANLIKE_MAX_JOB_BODY_BYTES`
  (1 MiB: a job's parameters and its demo episode ids; `LARGER_BODY_ROUTES`). A `Content-Length`
  above the limit is answered 413 `payload_too_large` before anything is read; a body without
  one (chunked) is counted while the application reads it, and the chunk that crosses the limit
  raises the same 413 (`BodyTooLarge`, an `ApiError`), so no more than the limit is ever held.
- `SlidingWindowLimiter`: at most `limit` events per key within `window_s` (new participants
  and study joins per address, failed logins per address and per address and e-mail); counted
  in the database where several processes share it (`DatabaseWindowLimiter`, PostgreSQL), in
  memory where one process serves it (`MemoryWindowLimiter`, SQLite); `make_limiter` picks.
- `HashSlots`: at most `HUMANLIKE_PASSWORD_HASH_CONCURRENCY` password hashes at once (argon2
  takes 64 MiB each); a login waits up to `HUMANLIKE_PASSWORD_HASH_WAIT_S` for a slot, then is
  answered 503 `server_busy` with `Retry-After`.
- `client_address(connection)`: the address throttles and logs use: the TCP peer's, or, only
  when it is one of `HUMANLIKE_TRUSTED_PROXIES`, the client that proxy names in
  `X-Forwarded-For` (uvicorn's `ProxyHeadersMiddleware`, installed by `create_app` only then;
  the server runs uvicorn with its own proxy-header handling off).
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager, contextmanager
from typing import Protocol, cast

from sqlalchemy import ColumnElement, Engine, String, and_, delete, func, insert, select
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.db import lock_for_transaction, one_writer
from app.models import LimitEvent
from app.web.errors import ApiError
from app.web.security import hash_token

SCOPE_LENGTH: int = cast(String, LimitEvent.__table__.c.scope.type).length or 0
"""The longest name of a limiter (the `limit_events.scope` column's)."""

LARGER_BODY_ROUTES: dict[tuple[str, str], str] = {("POST", "/api/jobs"): "max_job_body_bytes"}
"""(method, path) of the routes allowed a larger body, and the setting that sizes it."""


class BodyTooLarge(ApiError):
    def __init__(self, limit: int) -> None:
        super().__init__(413, "payload_too_large", f"the request body is larger than {limit} bytes")
        self.limit = limit


def _error_response(status: int, code: str, message: str) -> tuple[Message, Message]:
    body = json.dumps({"error": {"code": code, "message": message}}).encode()
    start: Message = {
        "type": "http.response.start",
        "status": status,
        "headers": [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
            (b"connection", b"close"),
        ],
    }
    return start, {"type": "http.response.body", "body": body}


class BodyLimit:
    def __init__(self, app: ASGIApp, default_limit: int, limits: dict[tuple[str, str], int]):
        self.app = app
        self.default_limit = default_limit
        self.limits = limits

    def limit_for(self, scope: Scope) -> int:
        return self.limits.get((scope.get("method", ""), scope.get("path", "")), self.default_limit)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        declared = None
        for name, value in scope.get("headers", []):
            if name.lower() == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
        if declared is not None and declared > limit:
            for message in _error_response(413, "payload_too_large", BodyTooLarge(limit).detail):
                await send(message)
            return
        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        async def watching_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, watching_send)
        except BodyTooLarge as error:
            # Raised where no exception handler of the application caught it.
            if started:
                raise
            for message in _error_response(413, "payload_too_large", error.detail):
                await send(message)


def client_address(connection: HTTPConnection) -> str:
    """The client's address as the server believes it (see the module's docstring)."""
    return connection.client.host if connection.client else "unknown"


class SlidingWindowLimiter(Protocol):
    """At most `limit` events per key within `window_s` seconds: new participants and study joins
    per address (`take`), failed logins per address and per address and e-mail (`retry_after`,
    `record`, `reset`). An event leaves the window exactly `window_s` after it happened.

    Two implementations (`make_limiter` picks): `MemoryWindowLimiter` counts in this process
    (SQLite: one web process), `DatabaseWindowLimiter` in the `limit_events` table, so every web
    process and host on one PostgreSQL database counts the same events."""

    limit: int
    window_s: float

    def retry_after(self, key: str) -> float:
        """Seconds until `key` may act again; 0 when it may act now."""
        ...

    def record(self, key: str) -> None:
        """Count an event of `key`, over its limit or not."""
        ...

    def take(self, key: str) -> float:
        """Count an event unless `key` is over its limit; the wait (0 when counted)."""
        ...

    def reset(self, key: str) -> None:
        """Forget every event of `key` (a successful login forgets its failures)."""
        ...


def _wait(first: float, window_s: float, now: float) -> float:
    """The wait until the oldest event in the window leaves it (at least 1 ms: not 0)."""
    return max(first + window_s - now, 0.001)


class MemoryWindowLimiter:
    """`SlidingWindowLimiter` in this process's memory (deques of event times, keys forgotten
    once their events all left the window)."""

    def __init__(
        self, limit: int, window_s: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.limit = limit
        self.window_s = window_s
        self.clock = clock
        self._events: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _recent(self, key: str, now: float) -> deque[float]:
        events = self._events.get(key, deque())
        while events and events[0] <= now - self.window_s:
            events.popleft()
        if not events:
            self._events.pop(key, None)
        return events

    def retry_after(self, key: str) -> float:
        now = self.clock()
        with self._lock:
            events = self._recent(key, now)
            if len(events) < self.limit:
                return 0.0
            return _wait(events[0], self.window_s, now)

    def record(self, key: str) -> None:
        now = self.clock()
        with self._lock:
            self._events[key] = self._recent(key, now)
            self._events[key].append(now)

    def take(self, key: str) -> float:
        now = self.clock()
        with self._lock:
            events = self._recent(key, now)
            if len(events) >= self.limit:
                return _wait(events[0], self.window_s, now)
            self._events[key] = events
            events.append(now)
            return 0.0

    def reset(self, key: str) -> None:
        with self._lock:
            self._events.pop(key, None)


class DatabaseWindowLimiter:
    """`SlidingWindowLimiter` in the `limit_events` table: one row per event (`scope`, the key's
    SHA-256, the time), so every process on the database counts the same events.

    `take` is one transaction whose first statement serialises the key: on PostgreSQL a
    transaction-scoped advisory lock on it (`app.db.lock_for_transaction`: two processes taking
    the last place of one key take turns, and the second sees the first's row); on SQLite a
    write (deleting the key's expired events), which holds the database's one write lock until
    the commit, taken in turns within the process (`app.db.one_writer`). Keys are stored hashed
    (addresses and e-mails stay out of the table). Times are the hosts' wall clocks
    (`time.time`), compared across hosts as the heartbeats are: keep them synchronised. Each
    limiter also deletes its scope's events that left the window, at most once a window, in the
    transaction of an event."""

    def __init__(
        self,
        engine: Engine,
        scope: str,
        limit: int,
        window_s: float,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not 0 < len(scope) <= SCOPE_LENGTH:
            raise ValueError(f"a limiter's scope is 1 to {SCOPE_LENGTH} characters, not {scope!r}")
        self.engine = engine
        self.scope = scope
        self.limit = limit
        self.window_s = window_s
        self.clock = clock
        self._cleaned_at = -math.inf

    def _of(self, key_hash: str) -> ColumnElement[bool]:
        return and_(LimitEvent.scope == self.scope, LimitEvent.key_hash == key_hash)

    def _recent(self, session: Session, key_hash: str, now: float) -> tuple[int, float]:
        """How many events of the key lie in the window, and the time of the oldest."""
        count, first = session.execute(
            select(func.count(), func.min(LimitEvent.at)).where(
                self._of(key_hash), LimitEvent.at > now - self.window_s
            )
        ).one()
        return int(count), float(first) if first is not None else now

    def _insert(self, session: Session, key_hash: str, now: float) -> None:
        session.execute(insert(LimitEvent).values(scope=self.scope, key_hash=key_hash, at=now))
        if now - self._cleaned_at >= self.window_s:
            session.execute(
                delete(LimitEvent).where(
                    LimitEvent.scope == self.scope, LimitEvent.at <= now - self.window_s
                )
            )
            self._cleaned_at = now

    @contextmanager
    def _writing(self) -> Iterator[Session]:
        """A session whose block is one transaction, committed at its end."""
        with Session(self.engine) as session, one_writer(session), session.begin():
            yield session

    def retry_after(self, key: str) -> float:
        now = self.clock()
        with Session(self.engine) as session:
            count, first = self._recent(session, hash_token(key), now)
        return 0.0 if count < self.limit else _wait(first, self.window_s, now)

    def record(self, key: str) -> None:
        with self._writing() as session:
            self._insert(session, hash_token(key), self.clock())

    def take(self, key: str) -> float:
        key_hash = hash_token(key)
        with self._writing() as session:
            locked = lock_for_transaction(session, f"{self.scope}|{key_hash}")
            now = self.clock()
            if not locked:  # SQLite: a first write takes the database's write lock
                session.execute(
                    delete(LimitEvent).where(
                        self._of(key_hash), LimitEvent.at <= now - self.window_s
                    )
                )
            count, first = self._recent(session, key_hash, now)
            if count >= self.limit:
                return _wait(first, self.window_s, now)
            self._insert(session, key_hash, now)
            return 0.0

    def reset(self, key: str) -> None:
        with self._writing() as session:
            session.execute(delete(LimitEvent).where(self._of(hash_token(key))))


def make_limiter(engine: Engine, scope: str, limit: int, window_s: float) -> SlidingWindowLimiter:
    """The limiter a web process uses on `engine`'s database: shared through the database where
    several processes may serve it (PostgreSQL), in memory where one does (SQLite)."""
    if engine.dialect.name == "sqlite":
        return MemoryWindowLimiter(limit, window_s)
    return DatabaseWindowLimiter(engine, scope, limit, window_s)


def rate_limited(wait_s: float, what: str) -> ApiError:
    seconds = max(1, math.ceil(wait_s))
    return ApiError(
        429,
        "rate_limited",
        f"{what}; try again in {seconds} s",
        headers={"Retry-After": str(seconds)},
    )


class HashSlots:
    """At most `concurrency` password hashes at once in this process (an asyncio semaphore,
    taken before the hash goes to a thread, so waiting costs no thread and no memory)."""

    def __init__(self, concurrency: int, wait_s: float) -> None:
        self.concurrency = concurrency
        self.wait_s = wait_s
        self._semaphore: asyncio.Semaphore | None = None

    @asynccontextmanager
    async def slot(self) -> AsyncIterator[None]:
        if self._semaphore is None:
            self._semaphore = asyncio.Semaphore(self.concurrency)
        try:
            await asyncio.wait_for(self._semaphore.acquire(), timeout=self.wait_s)
        except TimeoutError:
            raise ApiError(
                503,
                "server_busy",
                "too many logins at once; try again in a few seconds",
                headers={"Retry-After": "2"},
            ) from None
        try:
            yield
        finally:
            self._semaphore.release()
