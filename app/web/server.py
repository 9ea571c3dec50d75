"""How the web service is served: uvicorn, configured once for `humanlike run` and `serve`.

`python -m app.web.server` (what `humanlike run` starts as its web child) and `serve(settings)`
(`humanlike serve`) run uvicorn with `uvicorn_config(settings)`:

- the ASGI factory `app.web.main:create_app`, per-message deflate off, the play protocol's
  64 KiB message limit, idle connections kept `HUMANLIKE_KEEP_ALIVE_TIMEOUT_S` (30 s);
- uvicorn's own proxy-header handling **off**: uvicorn would otherwise believe
  `X-Forwarded-For` from 127.0.0.1 by default. `create_app` believes it only from
  `HUMANLIKE_TRUSTED_PROXIES` (`app.web.limits`), for the throttles and the access log alike;
- `HeaderTimeoutProtocol` as the HTTP protocol: httptools' protocol (uvicorn's default when
  httptools is installed, which `uvicorn[standard]` does) plus a header-read timeout. uvicorn's
  `timeout_keep_alive` only runs between requests and stops at the first byte of the next one,
  so a client that sends half a request head (slowloris) held its connection for ever. Here a
  timer starts when a connection opens and when the first byte of a new request arrives, and
  closes the connection unless the whole request head has arrived within
  `HUMANLIKE_HEADER_TIMEOUT_S` (10 s); dribbling bytes does not extend it. Request bodies are
  bounded in size (`app.web.limits.BodyLimit`); their pace, and TLS, are left to the reverse
  proxy that production puts in front (README, "Production").
"""

from __future__ import annotations

import asyncio
from typing import Any

import uvicorn
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from app.play.protocol import WS_MAX_SIZE
from app.settings import Settings, get_settings


class HeaderTimeoutProtocol(HttpToolsProtocol):
    """httptools' HTTP protocol, closing connections whose request head is not in on time."""

    header_timeout_s = 10.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _disarm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing():
            self.logger.info("closing a connection whose request head took too long")
            self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def data_received(self, data: bytes) -> None:
        if self.cycle is None or self.cycle.response_complete:
            self._arm_header_timer()  # the first bytes of a new request head
        super().data_received(data)

    def on_headers_complete(self) -> None:
        self._disarm_header_timer()
        super().on_headers_complete()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_timer()
        super().connection_lost(exc)


def uvicorn_config(settings: Settings) -> uvicorn.Config:
    protocol = type(
        "ConfiguredHeaderTimeoutProtocol",
        (HeaderTimeoutProtocol,),
        {"header_timeout_s": settings.header_timeout_s},
    )
    return uvicorn.Config(
        "app.web.main:create_app",
        factory=True,
        host=settings.host,
        port=settings.port,
        http=protocol,
        proxy_headers=False,
        timeout_keep_alive=settings.keep_alive_timeout_s,
        ws_per_message_deflate=False,
        ws_max_size=WS_MAX_SIZE,
    )


def serve(settings: Settings | None = None) -> None:
    uvicorn.Server(uvicorn_config(settings or get_settings())).run()


if __name__ == "__main__":
    serve()
