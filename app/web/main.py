"""The web service: `create_app(settings)` builds the FastAPI application.

Run it with `humanlike run` (or `uvicorn app.web.main:create_app --factory
--ws-per-message-deflate false`, an ASGI factory so each process reads its settings at start-up).

`app.state` carries what routes need beyond dependencies: `settings`, `engine`,
`session_factory`, the limiters (`login_limiter`, `login_address_limiter`, `participant_limiter`,
`join_limiter`: `app.web.limits`) and `instance_id`, a random id of this server process that
the recorder writes on episodes so episodes left `running` by a dead process can be told apart;
its `server_instances` row and heartbeat (`app.play.instances.InstanceHeartbeat`) tell the
other web processes on the same database that it lives.

Routers come from `app.web.routes.ROUTERS`; static files are served under `/static`. The
lifespan runs the play service: it starts the recorder (`app.play.recorder.start_recorder`,
which first marks the episodes of dead processes `interrupted`) and the play hub
(`app.state.play_hub`, which rebuilds a dead process's episode when its participant resumes it
here, `app.play.rebuild`); at shutdown live episodes end `interrupted`, every queued step is
written, and the engine is disposed of.
Tokens and recruiting ids in URLs are redacted from uvicorn's logs (`app.web.logs`).
Outside everything (`HumanLikeApp`, `app.web.middleware`): the security headers on every HTTP
response, and the `Origin` check of every WebSocket handshake (`HUMANLIKE_ALLOWED_ORIGINS`).
FastAPI's generated docs (`/docs`, `/openapi.json`) are off, so the only routes anyone can reach
unauthenticated are the ones marked `PUBLIC`.
"""

from __future__ import annotations

import asyncio
import contextlib
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import cast

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool
from starlette.middleware.sessions import SessionMiddleware
from starlette.types import ASGIApp
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from app.db import database_is_up, make_engine, make_session_factory
from app.play.hub import PlayHub, PracticeLookup
from app.play.instances import InstanceHeartbeat
from app.play.places import SharedPlaces
from app.play.rebuild import EpisodeStore
from app.play.recorder import interrupt_orphaned_episodes, start_recorder
from app.settings import Settings, get_settings
from app.study.assignments import practice_assignment
from app.web.deps import PUBLIC
from app.web.errors import install_error_handlers
from app.web.limits import LARGER_BODY_ROUTES, BodyLimit, HashSlots, make_limiter
from app.web.logs import install_log_redaction
from app.web.middleware import SecurityHeaders, WebSocketOrigins
from app.web.routes import ROUTERS
from app.web.routes.clips import ClipAccess, ClipRoute
from games import GAMES

STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
SESSION_COOKIE = "humanlike_session"

health_router = APIRouter(dependencies=[PUBLIC])


@health_router.get("/healthz")
def healthz(request: Request) -> JSONResponse:
    """`{"status":"ok","db":"ok"}`; 503 with `"db":"down"` while the database is unreachable,
    or with `"recorder":"stalled"` and its `"reason"` while the recorder's writes fail (a full
    disk: the database answers, but refuses every write)."""
    body: dict[str, str] = {"status": "ok", "db": "ok"}
    recorder = getattr(request.app.state, "recorder", None)
    stalled = recorder.stalled() if recorder is not None else None
    if stalled is not None:
        body.update(status="unavailable", recorder="stalled", reason=stalled)
    if not database_is_up(request.app.state.engine):
        body.update(status="unavailable", db="down")
    return JSONResponse(body, status_code=200 if body["status"] == "ok" else 503)


class HumanLikeApp(FastAPI):
    """FastAPI with `app.web.middleware` and `app.web.limits.BodyLimit` wrapped round
    everything, the 500 handler included, a participant's clips answered inside them but before
    the application (`app.web.routes.clips.ClipRoute`), and, when proxies are trusted, uvicorn's
    `ProxyHeadersMiddleware` outermost (so the access log sees the client it names)."""

    allowed_origins: tuple[str, ...] = ()
    trusted_proxies: tuple[str, ...] = ()
    max_body_bytes: int = 64 * 1024
    larger_bodies: dict[tuple[str, str], int] = {}

    def build_middleware_stack(self) -> ASGIApp:
        stack = super().build_middleware_stack()
        limited = BodyLimit(stack, self.max_body_bytes, self.larger_bodies)
        # A participant's clips are answered before the application (app.web.routes.clips).
        clips = ClipRoute(limited, self, SESSION_COOKIE)
        app: ASGIApp = SecurityHeaders(WebSocketOrigins(clips, self.allowed_origins))
        if self.trusted_proxies:
            app = cast(ASGIApp, ProxyHeadersMiddleware(app, list(self.trusted_proxies)))  # type: ignore[arg-type]
        return app


def _practice_lookup(session_factory: sessionmaker[Session]) -> PracticeLookup:
    """The hub's check of a `start` message's study assignment (a database read, threaded)."""

    def lookup(participant_id: int, token: str, game: str) -> int:
        with session_factory() as session:
            return practice_assignment(session, participant_id, token, game)

    async def run(participant_id: int, token: str, game: str) -> int:
        return await run_in_threadpool(lookup, participant_id, token, game)

    return run


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    settings.ensure_dirs()
    install_log_redaction()
    engine = make_engine(settings.database_url)

    session_factory = make_session_factory(engine)
    instance_id = uuid.uuid4().hex

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        heartbeat = InstanceHeartbeat(
            session_factory,
            instance_id,
            sweep=lambda: interrupt_orphaned_episodes(
                session_factory, instance_id, registered_only=True
            ),
        )
        heartbeat.start()
        recorder = start_recorder(
            session_factory, instance_id, stall_after_s=settings.recorder_stall_s
        )
        hub = PlayHub(
            recorder,
            GAMES,
            resume_timeout_s=settings.play_resume_timeout_s,
            max_games=settings.play_max_games,
            games_per_participant=settings.play_games_per_participant,
            max_paused=settings.play_max_paused,
            games_per_address=settings.play_games_per_address,
            paused_per_address=settings.play_paused_per_address,
            recording_stalled=recorder.stalled,
            practice_lookup=_practice_lookup(session_factory),
            history_store=EpisodeStore(
                session_factory, instance_id, settings.play_resume_timeout_s
            ),
            # The address caps across processes where several may share the database; SQLite
            # serves one web process, whose own counts are all there is.
            places=(
                SharedPlaces(session_factory, instance_id)
                if engine.dialect.name != "sqlite"
                else None
            ),
        )
        app.state.play_hub = hub
        app.state.recorder = recorder
        watcher = asyncio.create_task(hub.watch_recorder())
        try:
            yield
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
            await hub.shutdown()
            recorder.stop()
            heartbeat.stop()
        engine.dispose()

    app = HumanLikeApp(
        title="HumanLike", docs_url=None, redoc_url=None, openapi_url=None, lifespan=lifespan
    )
    app.allowed_origins = tuple(settings.allowed_origin_list)
    app.trusted_proxies = tuple(settings.trusted_proxy_list)
    app.max_body_bytes = settings.max_body_bytes
    app.larger_bodies = {
        route: getattr(settings, setting) for route, setting in LARGER_BODY_ROUTES.items()
    }
    app.state.settings = settings
    app.state.engine = engine
    app.state.session_factory = session_factory
    # Shared by every web process and host on PostgreSQL (app.web.limits.make_limiter).
    app.state.login_limiter = make_limiter(
        engine, "login", settings.login_attempts_per_window, settings.login_window_s
    )
    app.state.participant_limiter = make_limiter(
        engine, "participants", settings.participants_per_window, settings.participants_window_s
    )
    app.state.join_limiter = make_limiter(
        engine, "joins", settings.joins_per_window, settings.joins_window_s
    )
    app.state.login_address_limiter = make_limiter(
        engine, "login_address", settings.login_failures_per_address, settings.login_window_s
    )
    app.state.hash_slots = HashSlots(
        settings.password_hash_concurrency, settings.password_hash_wait_s
    )
    app.state.instance_id = instance_id
    app.state.clip_access = ClipAccess()

    app.add_middleware(
        SessionMiddleware,
        secret_key=settings.resolved_secret_key(),
        session_cookie=SESSION_COOKIE,
        max_age=settings.session_max_age_s,
        same_site="lax",
        https_only=settings.cookie_secure,
    )
    install_error_handlers(app)
    app.include_router(health_router)
    for router in ROUTERS:
        app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
