"""FastAPI dependencies shared by every router, as `Annotated` aliases, and the public marker.

Aliases:

- `SettingsDep`: the app's `Settings` (`app.state.settings`).
- `SessionDep`: a SQLAlchemy `Session`, closed after the request; routes commit explicitly.
- `CurrentUser`: the logged-in, active `User`. Anonymous: 401 JSON for API calls, a 303 redirect
  to `/login?next=...` for browser pages (`app.web.errors`), close 1008 for websockets. For a
  state-changing method (POST, PUT, PATCH, DELETE) it also checks CSRF: the session's token must
  come back as the `csrf_token` form field or the `X-CSRF-Token` header, else 403 `csrf_failed`.
- `AdminUser`, `ExperimenterUser`: `CurrentUser` with a role, from `require_role(...)`; a wrong
  role gets 403. Admins may do everything experimenters may.
- `RowId`: an integer parameter naming a row by its id (e.g. `participant`), bounded to the id
  columns' range (INTEGER: 1 … 2³¹ − 1 on PostgreSQL), so that a huge number is a 422 naming the
  parameter rather than an overflow inside the database driver.

Access is closed by default. **Every route is private unless it is explicitly marked public**:
add `PUBLIC` to the route's or its router's `dependencies`,

    router = APIRouter(dependencies=[PUBLIC])            # every route of the router
    @router.get("/thing", dependencies=[PUBLIC])          # one route

`is_public(route)` reads the marker; `tests/app/web/test_routes_auth_walk.py` walks every route of
the app (`iter_routes(app)`) and checks that each route without it refuses anonymous requests and
wrong roles. A public route that still wants to know the user asks for `OptionalUser`. `/static` (a
mount, not a route) is public.

The session cookie (Starlette's `SessionMiddleware`: itsdangerous-signed, HttpOnly,
SameSite=Lax) holds `user_id`, `login` (the token of its server-side login, `login_sessions`:
`optional_user` accepts the cookie only while that login is live) and `csrf` for staff, and
whatever the play routes keep for a participant (`participant_id`). Pages are rendered by
`app.web.templating`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Request
from fastapi.params import Depends as DependsParam
from fastapi.routing import iter_route_contexts
from pydantic import Field
from sqlalchemy.orm import Session
from starlette.exceptions import WebSocketException
from starlette.requests import HTTPConnection
from starlette.websockets import WebSocket

from app.models import Role, User
from app.settings import Settings
from app.web.errors import ApiError
from app.web.security import login_user_id, tokens_match

UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
CSRF_FORM_FIELD = "csrf_token"
CSRF_HEADER = "X-CSRF-Token"
FORM_CONTENT_TYPES = ("application/x-www-form-urlencoded", "multipart/form-data")


async def public_route() -> None:
    """The marker of a route that anyone may call; does nothing when it runs (on the event
    loop: a sync marker would cost every public request a hop to a worker thread)."""


PUBLIC = Depends(public_route)

MAX_ROW_ID = 2**31 - 1
"""The largest value of an INTEGER id column on PostgreSQL (ids start at 1)."""

RowId = Annotated[int, Field(ge=1, le=MAX_ROW_ID)]


def is_public(route: Any) -> bool:
    """Whether a route (an entry of `iter_routes`) carries the `PUBLIC` marker."""
    dependencies: list[DependsParam] = list(getattr(route, "dependencies", []) or [])
    return any(dependency.dependency is public_route for dependency in dependencies)


def iter_routes(app: FastAPI) -> Iterator[Any]:
    """Every route the app serves, with the dependencies and path it has once included.

    FastAPI >= 0.16x keeps included routers as a tree (`app.routes` holds the routers);
    `fastapi.routing.iter_route_contexts` flattens it. Each entry has `path`, `methods`,
    `dependencies`, `dependant` and `original_route` (the `APIRoute`, `APIWebSocketRoute` or
    `Mount` as declared).
    """
    yield from iter_route_contexts(app.routes)


def get_settings_dep(connection: HTTPConnection) -> Settings:
    return connection.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


def get_session(connection: HTTPConnection) -> Iterator[Session]:
    with connection.app.state.session_factory() as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


async def submitted_csrf_token(request: Request) -> str | None:
    """The token a request carries: the header, else the form field of a form post."""
    header = request.headers.get(CSRF_HEADER)
    if header:
        return header
    if request.headers.get("content-type", "").startswith(FORM_CONTENT_TYPES):
        value = (await request.form()).get(CSRF_FORM_FIELD)
        return value if isinstance(value, str) else None
    return None


async def verify_csrf(request: Request) -> None:
    """403 `csrf_failed` unless the request carries the session's CSRF token."""
    if not tokens_match(request.session.get("csrf"), await submitted_csrf_token(request)):
        raise ApiError(403, "csrf_failed", "missing or wrong CSRF token; reload the page")


async def _csrf_for_logged_in(connection: HTTPConnection) -> None:
    # An anonymous session has nothing to forge; it is refused with 401 by `get_current_user`.
    if (
        isinstance(connection, Request)
        and connection.method in UNSAFE_METHODS
        and connection.session.get("user_id") is not None
    ):
        await verify_csrf(connection)


def optional_user(connection: HTTPConnection, session: SessionDep) -> User | None:
    """The logged-in active user, or None."""
    user_id = connection.session.get("user_id")
    if user_id is None:
        return None
    if login_user_id(session, connection.session.get("login")) != user_id:
        return None  # logged out, deactivated, password changed, expired, or a forged cookie
    user = session.get(User, user_id)
    if user is None or not user.active:
        return None
    return user


OptionalUser = Annotated[User | None, Depends(optional_user)]


def get_current_user(
    connection: HTTPConnection,
    user: OptionalUser,
    _csrf: Annotated[None, Depends(_csrf_for_logged_in)],
) -> User:
    if user is None:
        if isinstance(connection, WebSocket):
            raise WebSocketException(code=1008, reason="not_authenticated")
        raise ApiError(401, "not_authenticated", "log in first")
    return user


CurrentUser = Annotated[User, Depends(get_current_user)]


class RoleRequirement:
    """A dependency admitting only users whose role is in `allowed_roles`."""

    def __init__(self, *allowed_roles: Role) -> None:
        self.allowed_roles = frozenset(allowed_roles)

    def __call__(self, connection: HTTPConnection, user: CurrentUser) -> User:
        if user.role not in self.allowed_roles:
            if isinstance(connection, WebSocket):
                raise WebSocketException(code=1008, reason="forbidden")
            raise ApiError(403, "forbidden", f"this needs the role {self.describe()}")
        return user

    def describe(self) -> str:
        return " or ".join(sorted(role.value for role in self.allowed_roles))


def require_role(*roles: Role) -> Any:
    """`Depends` on a user with one of `roles` (use in `Annotated[User, require_role(...)]`)."""
    return Depends(RoleRequirement(*roles))


AdminUser = Annotated[User, require_role(Role.ADMIN)]
ExperimenterUser = Annotated[User, require_role(Role.EXPERIMENTER, Role.ADMIN)]


def route_roles(route: Any) -> frozenset[Role] | None:
    """The roles a route admits (intersection of its role requirements); None when unrestricted."""
    dependant = getattr(route, "dependant", None)
    if dependant is None:
        return None
    allowed: frozenset[Role] | None = None
    pending = [dependant]
    while pending:
        current = pending.pop()
        call: Callable[..., Any] | None = current.call
        if isinstance(call, RoleRequirement):
            allowed = call.allowed_roles if allowed is None else allowed & call.allowed_roles
        pending.extend(current.dependencies)
    return allowed
