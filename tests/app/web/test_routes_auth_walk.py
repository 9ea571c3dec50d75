"""Every route of the app is public by an explicit marker, or refuses strangers and wrong roles.

The walk covers whatever `create_app` mounts (every router of `app.web.routes.ROUTERS`), so
a new private route is checked the day it is added. For each route without `PUBLIC`:

- anonymous: 401 `not_authenticated` as JSON; for a browser page (a GET outside `/api/` with
  `Accept: text/html`) a 303 redirect to `/login?next=...`; websockets close with 1008;
- logged in with a role the route does not admit (`require_role`): 403 `forbidden`.
"""

import re
from collections.abc import MutableMapping
from typing import Annotated, Any

import pytest
from fastapi import APIRouter, Depends, FastAPI, WebSocket
from fastapi.routing import APIRoute, APIWebSocketRoute
from fastapi.testclient import TestClient
from starlette.requests import HTTPConnection
from starlette.routing import Mount
from starlette.websockets import WebSocketDisconnect

from app.models import Role, User
from app.web.deps import CurrentUser, RoleRequirement, is_public, iter_routes, route_roles
from tests.conftest import Account

PUBLIC_MOUNTS = {"/static"}
PATH_PARAMETER = re.compile(r"{[^}]+}")
CHECKED_METHODS = {"GET", "POST", "PUT", "PATCH", "DELETE"}


def concrete_path(template: str) -> str:
    return PATH_PARAMETER.sub("1", template)


def route_violations(app: FastAPI, clients_by_role: dict[Role, TestClient]) -> list[str]:
    """What is wrong with the app's access control; empty when every route is sound."""
    anonymous = TestClient(app)
    problems: list[str] = []
    for route in iter_routes(app):
        declared = route.original_route
        if isinstance(declared, Mount):
            if route.path not in PUBLIC_MOUNTS:
                problems.append(f"mount {route.path} is not a known public mount")
            continue
        if is_public(route):
            continue
        path = concrete_path(route.path)
        if isinstance(declared, APIWebSocketRoute):
            try:
                with anonymous.websocket_connect(path) as socket:
                    socket.receive_text()
                problems.append(f"WS {route.path}: accepted an anonymous connection")
            except WebSocketDisconnect as closed:
                if closed.code != 1008:
                    problems.append(f"WS {route.path}: closed with {closed.code}, not 1008")
            continue
        if not isinstance(declared, APIRoute):
            problems.append(f"{route.path} is not an API route and cannot be checked")
            continue
        allowed = route_roles(route)
        for method in sorted(route.methods & CHECKED_METHODS):
            label = f"{method} {route.path}"
            response = anonymous.request(method, path, follow_redirects=False)
            if response.status_code != 401 or _code(response) != "not_authenticated":
                problems.append(f"{label}: anonymous got {response.status_code}")
            if method == "GET" and not path.startswith("/api/"):
                page = anonymous.get(path, headers={"accept": "text/html"}, follow_redirects=False)
                location = page.headers.get("location", "")
                if page.status_code != 303 or not location.startswith("/login?next="):
                    problems.append(f"{label}: anonymous page got {page.status_code} {location}")
            for role, client in clients_by_role.items():
                if allowed is None or role in allowed:
                    continue
                refused = client.request(method, path, follow_redirects=False)
                if refused.status_code != 403 or _code(refused) != "forbidden":
                    problems.append(f"{label}: {role.value} got {refused.status_code}")
    return problems


def _code(response: Any) -> str | None:
    try:
        return response.json()["error"]["code"]
    except (ValueError, KeyError, TypeError):
        return None


@pytest.fixture
def clients_by_role(
    client: TestClient, admin_user: Account, experimenter_user: Account, login: Any
) -> dict[Role, TestClient]:
    by_role = {}
    for account in (admin_user, experimenter_user):
        role_client = TestClient(client.app)
        login(role_client, account)
        by_role[account.role] = role_client
    return by_role


def test_every_private_route_refuses_strangers_and_wrong_roles(
    client: TestClient, clients_by_role: dict[Role, TestClient]
) -> None:
    assert route_violations(client.app, clients_by_role) == []


def test_the_walk_sees_the_staff_routes_and_the_public_ones(client: TestClient) -> None:
    private = {route.path for route in iter_routes(client.app) if not is_public(route)}
    public = {route.path for route in iter_routes(client.app) if is_public(route)}
    assert {"/admin", "/admin/users", "/experimenter", "/logout", "/api/me"} <= private
    assert {"/healthz", "/login", "/"} <= public
    by_path = {route.path: route for route in iter_routes(client.app)}
    assert route_roles(by_path["/admin/users"]) == {Role.ADMIN}
    # Experimenters read the policies (their study form asks for policy ids), read-only; the
    # jobs, the launching and a policy's page and file stay the admins'.
    staff = {Role.ADMIN, Role.EXPERIMENTER}
    for path in ("/api/policies", "/api/policies/{policy_id}", "/console/policies"):
        assert route_roles(by_path[path]) == staff, path
    admin_paths = [
        "/api/jobs",
        "/api/jobs/{job_id}",
        "/console/jobs",
        "/console/policies/{policy_id}",
        "/console/policies/{policy_id}/file",
    ]
    for path in admin_paths:
        assert route_roles(by_path[path]) == {Role.ADMIN}, path


def test_the_walk_catches_an_unprotected_route_and_a_role_hole(
    client: TestClient, clients_by_role: dict[Role, TestClient]
) -> None:
    app = client.app
    leaky = APIRouter()

    @leaky.get("/leaky/{item}")
    def leaky_route(item: str) -> dict[str, str]:
        return {"item": item}

    @leaky.post("/logged-in-only")
    def any_user_route(user: CurrentUser) -> dict[str, str]:
        return {"email": user.email}

    class ForgetfulRequirement(RoleRequirement):
        """Declares the admin role (so the walk expects it) but never checks it: a role hole."""

        def __call__(self, connection: HTTPConnection, user: CurrentUser) -> User:
            return user

    @leaky.get("/api/admin-only", dependencies=[Depends(ForgetfulRequirement(Role.ADMIN))])
    def role_hole_route() -> dict[str, str]:
        return {"secret": "for admins"}

    @leaky.websocket("/ws/leaky")
    async def leaky_socket(websocket: WebSocket) -> None:
        await websocket.accept()
        await websocket.send_text("hello, stranger")
        await websocket.close()

    app.include_router(leaky)
    problems = route_violations(app, clients_by_role)
    assert "GET /leaky/{item}: anonymous got 200" in problems
    assert "GET /leaky/{item}: anonymous page got 200 " in problems
    assert "GET /api/admin-only: experimenter got 200" in problems
    assert "WS /ws/leaky: accepted an anonymous connection" in problems
    # The sound routes added beside them are not reported; the admin passes the role hole.
    assert not any("/logged-in-only" in problem for problem in problems)
    assert not any("admin got" in problem for problem in problems)
    assert len(problems) == 4, problems


async def _nothing_received() -> MutableMapping[str, Any]:
    return {"type": "websocket.disconnect"}


async def _ignore_sent(message: MutableMapping[str, Any]) -> None:
    return None


def test_a_wrong_role_is_refused_with_403_over_http_and_1008_over_a_socket() -> None:
    from starlette.exceptions import WebSocketException
    from starlette.requests import Request

    from app.web.errors import ApiError

    admins_only = RoleRequirement(Role.ADMIN)
    experimenter = User(email="e@example.org", role=Role.EXPERIMENTER)
    request = Request({"type": "http", "method": "GET", "path": "/", "headers": []})
    with pytest.raises(ApiError) as http_refusal:
        admins_only(request, experimenter)
    assert (http_refusal.value.status_code, http_refusal.value.code) == (403, "forbidden")
    assert http_refusal.value.detail == "this needs the role admin"
    socket = WebSocket(
        {"type": "websocket", "path": "/ws", "headers": []}, _nothing_received, _ignore_sent
    )
    with pytest.raises(WebSocketException) as socket_refusal:
        admins_only(socket, experimenter)
    assert (socket_refusal.value.code, socket_refusal.value.reason) == (1008, "forbidden")
    admin = User(email="a@example.org", role=Role.ADMIN)
    assert admins_only(socket, admin) is admin
    assert RoleRequirement(Role.EXPERIMENTER, Role.ADMIN).describe() == "admin or experimenter"


def test_a_routes_roles_are_the_intersection_of_its_requirements() -> None:
    staff = APIRouter(dependencies=[Depends(RoleRequirement(Role.ADMIN, Role.EXPERIMENTER))])

    @staff.get("/both")
    def both(user: Annotated[User, Depends(RoleRequirement(Role.ADMIN))]) -> None:
        return None

    @staff.get("/staff")
    def staff_only() -> None:
        return None

    app = FastAPI()
    app.include_router(staff)
    by_path = {route.path: route for route in iter_routes(app)}
    assert route_roles(by_path["/both"]) == {Role.ADMIN}
    assert route_roles(by_path["/staff"]) == {Role.ADMIN, Role.EXPERIMENTER}
    assert route_roles(Mount("/files", app=FastAPI())) is None  # no dependencies to read
