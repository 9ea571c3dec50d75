"""Every API error is `{"error": {"code", "message"}}` with the right status; pages get HTML."""

from pathlib import Path
from typing import Any

import pytest
from fastapi import APIRouter, FastAPI, HTTPException
from fastapi.testclient import TestClient
from pydantic import BaseModel
from sqlalchemy.exc import IntegrityError, OperationalError

from app.settings import Settings
from app.web.deps import PUBLIC
from app.web.errors import ApiError
from app.web.main import create_app


class Thing(BaseModel):
    name: str
    size: int


def error_app(settings: Settings) -> FastAPI:
    """The real app plus public routes that fail in each of the ways routes fail."""
    app = create_app(settings)
    failing = APIRouter(dependencies=[PUBLIC])

    @failing.post("/api/things")
    def make_thing(thing: Thing) -> dict[str, Any]:
        return thing.model_dump()

    @failing.get("/api/bad/{status}")
    def plain_http_error(status: int) -> None:
        raise HTTPException(status_code=status, detail=f"plain {status}")

    @failing.get("/api/conflict")
    def conflict() -> None:
        raise ApiError(409, "already_there", "that thing exists")

    @failing.get("/api/unique-violation")
    def unique_violation() -> None:
        raise IntegrityError("INSERT ...", {}, Exception("duplicate key"))

    @failing.get("/api/database-gone")
    def database_gone() -> None:
        raise OperationalError("SELECT 1", {}, Exception("connection refused"))

    @failing.get("/api/bug")
    def bug() -> None:
        raise RuntimeError("a bug")

    app.include_router(failing)
    return app


@pytest.fixture
def db_url(tmp_path: Path) -> str:
    """SQLite only: the error format does not depend on the database (see test_health.py for
    a real PostgreSQL outage)."""
    return f"sqlite:///{tmp_path / 'errors.db'}"


@pytest.fixture
def api(settings: Settings) -> TestClient:
    return TestClient(error_app(settings), raise_server_exceptions=False)


@pytest.mark.parametrize(
    ("method", "path", "status", "code"),
    [
        ("GET", "/no/such/route", 404, "not_found"),
        ("DELETE", "/healthz", 405, "method_not_allowed"),
        ("GET", "/api/bad/400", 400, "bad_request"),
        ("GET", "/api/me", 401, "not_authenticated"),
        ("GET", "/api/bad/403", 403, "forbidden"),
        ("POST", "/login", 422, "validation_error"),
        ("GET", "/api/conflict", 409, "already_there"),
        ("GET", "/api/unique-violation", 409, "conflict"),
        ("GET", "/api/database-gone", 503, "database_unavailable"),
        ("GET", "/api/bug", 500, "internal_error"),
    ],
)
def test_errors_are_json_with_code_and_message(
    api: TestClient, method: str, path: str, status: int, code: str
) -> None:
    response = api.request(method, path)
    assert response.status_code == status
    assert response.headers["content-type"].startswith("application/json")
    error = response.json()["error"]
    assert error["code"] == code
    assert isinstance(error["message"], str) and error["message"]


def test_validation_errors_name_each_field(api: TestClient) -> None:
    response = api.post("/api/things", json={"size": "big"})
    assert response.status_code == 422
    error = response.json()["error"]
    locations = {tuple(detail["loc"]) for detail in error["details"]}
    assert locations == {("body", "name"), ("body", "size")}
    assert "body.name" in error["message"] and "body.size" in error["message"]


def test_malformed_json_is_a_validation_error(api: TestClient) -> None:
    response = api.post(
        "/api/things", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "validation_error"


def test_internal_errors_do_not_leak_details(api: TestClient) -> None:
    assert "a bug" not in api.get("/api/bug").text


def test_browser_pages_get_an_html_error_page(api: TestClient) -> None:
    response = api.get("/no/such/page", headers={"accept": "text/html"})
    assert response.status_code == 404
    assert response.headers["content-type"].startswith("text/html")
    assert "Error 404" in response.text


def test_api_paths_stay_json_even_for_browsers(api: TestClient) -> None:
    response = api.get("/api/nothing", headers={"accept": "text/html"})
    assert response.status_code == 404
    assert response.json()["error"]["code"] == "not_found"
