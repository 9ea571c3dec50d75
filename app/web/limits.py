"""Limits on what one client may make the web process do: request bodies, per-address rates,
concurrent password hashes, and the client address they are all keyed on.

- `BodyLimit` (ASGI middleware, outside everything): every HTTP request body is at most
  `HUMANLIKE_MAX_BODY_BYTES` (64 KiB), `POST /api/jobs` at most `HUMANLIKE_MAX_JOB_BODY_BYTES`
  (1 MiB: a job's parameters and its demo episode ids; `LARGER_BODY_ROUTES`). A `Content-Length`
  above the limit is answered 413 `payload_too_large` before anything is read; a body without
  one (chunked) is counted while the application reads it, and the chunk that crosses the limit
  raises the same 413 (`BodyTooLarge`, an `ApiError`), so no more than the limit is ever held.
- `SlidingWindowLimiter`: at most `limit` events per key within `window_s` (new participants
  per address, failed logins per address and per address and e-mail).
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
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.web.errors import ApiError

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


class SlidingWindowLimiter:
    """At most `limit` events per key within `window_s` seconds (in this process)."""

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
        """Seconds until `key` may act again; 0 when it may act now."""
        now = self.clock()
        with self._lock:
            events = self._recent(key, now)
            if len(events) < self.limit:
                return 0.0
            return max(events[0] + self.window_s - now, 0.001)

    def record(self, key: str) -> None:
        now = self.clock()
        with self._lock:
            self._events[key] = self._recent(key, now)
            self._events[key].append(now)

    def take(self, key: str) -> float:
        """Record an event unless the key is over its limit; the wait (0 when recorded)."""
        now = self.clock()
        with self._lock:
            events = self._recent(key, now)
            if len(events) >= self.limit:
                return max(events[0] + self.window_s - now, 0.001)
            self._events[key] = events
            events.append(now)
            return 0.0

    def reset(self, key: str) -> None:
        with self._lock:
            self._events.pop(key, None)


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
