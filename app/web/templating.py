"""The HTML side of the service: the Jinja templates of `app/web/templates` and `render`.

`render(request, name, context, user=...)` gives a page the current user and the session's CSRF
token (`app.web.security.csrf_token`) that every page's forms need; `confirm_page` asks before
an irreversible action. Error pages (`app.web.errors`) use `templates` directly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import Request
from fastapi.templating import Jinja2Templates
from starlette.responses import Response

from app.models import User
from app.web.security import csrf_token

templates = Jinja2Templates(directory=str(Path(__file__).parent / "templates"))


def render(
    request: Request,
    name: str,
    context: dict[str, Any] | None = None,
    *,
    user: User | None = None,
    status_code: int = 200,
) -> Response:
    """A page from `app/web/templates` with `user` and `csrf_token` in its context."""
    page_context = {"user": user, "csrf_token": csrf_token(request), **(context or {})}
    return templates.TemplateResponse(request, name, page_context, status_code=status_code)


CONFIRMED = "yes"
"""The `confirm` form field of a confirmed irreversible action (`confirm_page`)."""


def confirm_page(
    request: Request,
    user: User,
    *,
    title: str,
    lines: list[str],
    button: str,
    button_id: str,
    back: str,
) -> Response:
    """The page that asks before an action that cannot be undone (closing a study, deactivating
    an account): what it does, a button posting the same form again with `confirm=yes` to the
    same address, and a way back. The action's route shows it for a post without `confirm`, so
    no single click, stray or replayed, does it."""
    context = {"title": title, "lines": lines, "button": button, "button_id": button_id,
               "back": back, "action": request.url.path}  # fmt: skip
    return render(request, "confirm.html", context, user=user)
