"""ASGI middleware that wraps the whole application (outside even the 500 handler):

- `SecurityHeaders`: every HTTP response carries a Content-Security-Policy without inline
  scripts or styles (`CONTENT_SECURITY_POLICY`; pages keep their scripts and styles in
  `static/`, and page data in `<script type="application/json">` blocks, which are never run),
  `X-Frame-Options: DENY`, `X-Content-Type-Options: nosniff` and `Referrer-Policy: no-referrer`
  (participants' recruiting ids ride in page URLs). A header a route set itself is kept.
- `WebSocketOrigins`: a WebSocket handshake whose `Origin` header names neither this site (the
  origin's host and port are the request's `Host`, either scheme, so TLS may end at a proxy) nor
  one of `HUMANLIKE_ALLOWED_ORIGINS` is refused (HTTP 403, before the application sees it), so a
  page of another site cannot open a socket with a visitor's cookie. A client that sends no
  `Origin` (not a browser: the Python client with `?token=`, bots) is let through.
"""

from __future__ import annotations

from collections.abc import Iterable
from urllib.parse import urlsplit

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.settings import DEFAULT_PORTS, normalise_origin

CONTENT_SECURITY_POLICY = "; ".join(
    [
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self'",
        "img-src 'self' data:",
        "media-src 'self' blob:",  # the study page plays each clip from a fetched Blob
        "connect-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        "form-action 'self'",
        "frame-ancestors 'none'",
    ]
)

SECURITY_HEADERS: list[tuple[bytes, bytes]] = [
    (b"content-security-policy", CONTENT_SECURITY_POLICY.encode()),
    (b"x-frame-options", b"DENY"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
]


class SecurityHeaders:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers.extend(item for item in SECURITY_HEADERS if item[0] not in present)
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _host_and_port(netloc: str, scheme: str) -> tuple[str, int] | None:
    parts = urlsplit(f"{scheme}://{netloc}")
    try:
        port = parts.port
    except ValueError:
        return None
    if not parts.hostname:
        return None
    return parts.hostname.lower(), port if port is not None else DEFAULT_PORTS[scheme]


def origin_allowed(origin: str, host: str, allowed: Iterable[str]) -> bool:
    """Whether a handshake with this `Origin` and `Host` may proceed."""
    try:
        normalised = normalise_origin(origin)
    except ValueError:
        return False
    if normalised in allowed:
        return True
    scheme = normalised.split("://", 1)[0]
    theirs = _host_and_port(normalised.split("://", 1)[1], scheme)
    # Host carries no scheme: its port defaults to the origin's scheme's default.
    ours = _host_and_port(host, scheme)
    return theirs is not None and theirs == ours


class WebSocketOrigins:
    def __init__(self, app: ASGIApp, allowed_origins: Iterable[str] = ()) -> None:
        self.app = app
        self.allowed = frozenset(allowed_origins)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":
            headers = {name.lower(): value for name, value in scope.get("headers", [])}
            origin = headers.get(b"origin")
            host = headers.get(b"host", b"").decode("latin-1")
            if origin is not None and not origin_allowed(
                origin.decode("latin-1"), host, self.allowed
            ):
                message = await receive()
                if message["type"] == "websocket.connect":
                    await send({"type": "websocket.close", "code": 1008, "reason": "bad_origin"})
                return
        await self.app(scope, receive, send)
