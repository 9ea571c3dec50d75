"""One error format for the whole service.

Every API error is JSON `{"error": {"code": "...", "message": "..."}}` with the matching HTTP
status; validation errors add `"details"` (one entry per problem, FastAPI's `loc` and a `msg`
a person understands: a validator's own sentence, without pydantic's "Value error, "). Raise
`ApiError(status, code, message)` from routes and dependencies for errors with a specific code;
a plain `HTTPException` gets the generic code of its status (`STATUS_CODES`).

HTML pages are the exception: a browser navigation (a GET or form POST outside `/api/` that
accepts `text/html`) gets a small HTML error page, and a 401 there becomes a 303 redirect to
`/login?next=...`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any, TypeVar
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, RedirectResponse, Response
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.web.templating import templates

log = logging.getLogger(__name__)

Row = TypeVar("Row")

STATUS_CODES: dict[int, str] = {
    400: "bad_request",
    401: "not_authenticated",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "too_large",
    422: "validation_error",
    429: "rate_limited",
    500: "internal_error",
    503: "unavailable",
}


class ApiError(StarletteHTTPException):
    """An HTTP error with a machine-readable `code` (e.g. `consent_required`)."""

    def __init__(
        self, status_code: int, code: str, message: str, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(status_code=status_code, detail=message, headers=headers)
        self.code = code


def error_body(code: str, message: str, **extra: Any) -> dict[str, Any]:
    return {"error": {"code": code, "message": message, **extra}}


def row_or_404(session: Session, model: type[Row], key: int | str, what: str) -> Row:
    """The `model` row whose primary key is `key`, or a 404 `not_found` saying there is no such
    `what` (a text key is quoted and cut to 64 characters, as it came from the client)."""
    row = session.get(model, key)
    if row is None:
        shown = key if isinstance(key, int) else repr(key[:64])
        raise ApiError(404, "not_found", f"no {what} {shown}")
    return row


def wants_html(request: Request) -> bool:
    """A browser page request rather than an API call."""
    return not request.url.path.startswith("/api/") and "text/html" in request.headers.get(
        "accept", ""
    )


def _html_error(request: Request, status_code: int, message: str) -> Response:
    return templates.TemplateResponse(
        request,
        "error.html",
        {"status_code": status_code, "message": message},
        status_code=status_code,
    )


def _respond(
    request: Request,
    status_code: int,
    code: str,
    message: str,
    headers: Mapping[str, str] | None = None,
    **extra: Any,
) -> Response:
    if wants_html(request):
        if status_code == 401:
            target = quote(
                request.url.path + (f"?{request.url.query}" if request.url.query else "")
            )
            return RedirectResponse(f"/login?next={target}", status_code=303)
        return _html_error(request, status_code, message)
    return JSONResponse(
        error_body(code, message, **extra), status_code=status_code, headers=headers
    )


async def http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    code = getattr(exc, "code", None) or STATUS_CODES.get(exc.status_code, "error")
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    return _respond(request, exc.status_code, code, message, headers=exc.headers)


def problem_text(item: Mapping[str, Any]) -> str:
    """A validation problem as people read it: a validator's own message as it wrote it
    (pydantic puts "Value error, " before it), else pydantic's."""
    error = (item.get("ctx") or {}).get("error")
    if item.get("type") == "value_error" and isinstance(error, ValueError):
        return str(error)
    return str(item.get("msg", ""))


async def validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    details = [
        {"loc": [str(part) for part in item.get("loc", ())], "msg": problem_text(item)}
        for item in exc.errors()
    ]
    message = "; ".join(f"{'.'.join(d['loc'])}: {d['msg']}" for d in details) or "invalid request"
    if wants_html(request):
        return _html_error(request, 422, message)
    return JSONResponse(error_body("validation_error", message, details=details), status_code=422)


async def database_unavailable(request: Request, exc: Exception) -> Response:
    log.warning("database error on %s: %s", request.url.path, exc)
    return _respond(request, 503, "database_unavailable", "the database is unavailable")


async def database_conflict(request: Request, exc: Exception) -> Response:
    # A unique or foreign-key constraint the route did not check first (e.g. a concurrent insert).
    log.info("integrity error on %s: %s", request.url.path, exc)
    return _respond(request, 409, "conflict", "the request conflicts with existing data")


async def internal_error(request: Request, exc: Exception) -> Response:
    log.exception("unhandled error on %s", request.url.path, exc_info=exc)
    return _respond(request, 500, "internal_error", "internal server error")


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(OperationalError, database_unavailable)
    app.add_exception_handler(IntegrityError, database_conflict)
    app.add_exception_handler(Exception, internal_error)
