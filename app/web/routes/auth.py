"""Logging in and out (staff only: admins and experimenters; participants never log in).

- `GET /login`: the login form (public).
- `POST /login`: form `email`, `password`, `csrf_token`, optional `next` (a local path). Failed
  attempts are limited per client address and e-mail (`HUMANLIKE_LOGIN_ATTEMPTS_PER_WINDOW` per
  `HUMANLIKE_LOGIN_WINDOW_S`) and per client address whatever the e-mail
  (`HUMANLIKE_LOGIN_FAILURES_PER_ADDRESS`); beyond that 429 with `Retry-After`. At most
  `HUMANLIKE_PASSWORD_HASH_CONCURRENCY` password checks run at once; a login that finds no slot
  within `HUMANLIKE_PASSWORD_HASH_WAIT_S` is answered 503 `server_busy` with `Retry-After`.
  Success starts a fresh session and a server-side login (`login_sessions`; new CSRF token, so a
  token seen before login is worthless after it) and redirects (303).
- `POST /logout`: ends the server-side login (a copy of the cookie stops working too) and the
  session.
- `GET /`: sends staff to their landing page; anyone else sees a neutral page saying what this
  is, with a link to the login for staff (participants arrive on a study's own link instead).
- `GET /favicon.ico`: the site's icon (also `static/favicon.svg`, linked from every page).
- `GET /api/me`: who is logged in, and the CSRF token for script clients (`X-CSRF-Token`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Form, Request
from fastapi.responses import FileResponse, RedirectResponse, Response
from starlette.concurrency import run_in_threadpool

from app.models import AuditLog, Role, User
from app.web.deps import PUBLIC, CurrentUser, OptionalUser, SessionDep, verify_csrf
from app.web.limits import HashSlots, SlidingWindowLimiter, client_address, rate_limited
from app.web.security import (
    authenticate,
    csrf_token,
    end_logins,
    new_token,
    start_login,
)
from app.web.templating import render

router = APIRouter()

STATIC_DIR = Path(__file__).resolve().parents[3] / "static"

LANDING_PAGES = {Role.ADMIN: "/admin", Role.EXPERIMENTER: "/experimenter"}


def landing_page(user: User) -> str:
    return LANDING_PAGES[user.role]


def safe_next(target: str | None) -> str | None:
    """`target` when it is a path on this site; never an absolute or protocol-relative URL."""
    if target and target.startswith("/") and not target.startswith(("//", "/\\")):
        return target
    return None


@router.get("/", dependencies=[PUBLIC])
def index(request: Request, user: OptionalUser) -> Response:
    if user:
        return RedirectResponse(landing_page(user), status_code=303)
    return render(request, "index.html")


@router.get("/favicon.ico", dependencies=[PUBLIC])
def favicon() -> FileResponse:
    return FileResponse(
        STATIC_DIR / "favicon.ico",
        media_type="image/x-icon",
        headers={"Cache-Control": "public, max-age=86400"},
    )


@router.get("/login", dependencies=[PUBLIC])
def login_page(request: Request, user: OptionalUser, next: str | None = None) -> Response:
    return render(request, "login.html", {"next": safe_next(next) or "", "error": None}, user=user)


@router.post("/login", dependencies=[PUBLIC])
async def login(
    request: Request,
    email: Annotated[str, Form(max_length=320)],
    password: Annotated[str, Form(max_length=1024)],
    next: Annotated[str, Form(max_length=2048)] = "",
) -> Response:
    await verify_csrf(request)
    limiter: SlidingWindowLimiter = request.app.state.login_limiter
    address_limiter: SlidingWindowLimiter = request.app.state.login_address_limiter
    client = client_address(request)
    key = f"{client}|{email.strip().lower()}"
    # The limiters may count in the database: off the event loop, as the hash is.
    wait_s = max(
        await run_in_threadpool(limiter.retry_after, key),
        await run_in_threadpool(address_limiter.retry_after, client),
    )
    if wait_s > 0:
        raise rate_limited(wait_s, "too many failed logins")
    hash_slots: HashSlots = request.app.state.hash_slots
    async with hash_slots.slot():
        user, login_token = await _authenticate_in_thread(request, email, password)
    if user is None or login_token is None:
        await run_in_threadpool(limiter.record, key)
        await run_in_threadpool(address_limiter.record, client)
        context: dict[str, Any] = {
            "next": safe_next(next) or "",
            "error": "Wrong e-mail or password.",
        }
        return render(request, "login.html", context, status_code=400)
    await run_in_threadpool(limiter.reset, key)
    request.session.clear()
    request.session["user_id"] = user.id
    request.session["login"] = login_token
    request.session["csrf"] = new_token()
    return RedirectResponse(safe_next(next) or landing_page(user), status_code=303)


async def _authenticate_in_thread(
    request: Request, email: str, password: str
) -> tuple[User | None, str | None]:
    # argon2 takes tens of milliseconds by design: keep it (and the DB) off the event loop.
    max_age_s = request.app.state.settings.session_max_age_s

    def check() -> tuple[User | None, str | None]:
        with request.app.state.session_factory() as session:
            user = authenticate(session, email, password)
            token = None
            if user is not None:
                token = start_login(session, user, max_age_s)
                session.add(AuditLog(user_id=user.id, action="login", target=user.email))
            session.commit()
            return user, token

    return await run_in_threadpool(check)


@router.post("/logout")
def logout(request: Request, _user: CurrentUser, session: SessionDep) -> RedirectResponse:
    end_logins(session, "logout", token=request.session.get("login"))
    session.commit()
    request.session.clear()
    return RedirectResponse("/login", status_code=303)


@router.get("/api/me")
def me(request: Request, user: CurrentUser) -> dict[str, Any]:
    return {
        "id": user.id,
        "email": user.email,
        "role": user.role.value,
        "csrf_token": csrf_token(request),
    }
