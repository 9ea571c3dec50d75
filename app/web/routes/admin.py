"""Staff landing pages and account administration.

- `GET /admin` (admin): who is logged in, and what the job queue holds.
- `GET /admin/users` (admin): the accounts; `POST /admin/users` (admin, form `email`, `role`,
  `password`, `csrf_token`) adds one (400 naming the problem, 409 for a taken e-mail).
- `POST /admin/users/{id}/deactivate` (admin, form `csrf_token`, `confirm=yes`): the account
  can no longer log in and every login it has ends at once (not one's own account: 400);
  without `confirm=yes` it answers a page that asks to confirm, and changes nothing.
- `POST /admin/users/{id}/activate` (admin, form `csrf_token`): a deactivated account may log in
  again (afresh: its old logins stay ended).
- `POST /admin/users/{id}/role` (admin, form `role`, `csrf_token`): another role, at once for
  the account's live logins (not one's own: 400; never away from the last active admin: 400).
- `GET /experimenter` (experimenter or admin): the experimenter's landing page: what has been
  recorded (episodes and frames per game and source), with links to the recordings.

Both link the staff pages: the admin console (`/console/...`, `app.web.routes.console`) and the
recordings (`/recordings`, `app.web.routes.recordings`).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Form, Request
from fastapi.responses import RedirectResponse, Response
from sqlalchemy import func, select

from app.models import AuditLog, Episode, Job, Role, User
from app.web.deps import AdminUser, ExperimenterUser, RowId, SessionDep
from app.web.errors import ApiError, row_or_404
from app.web.security import (
    AccountError,
    DuplicateAccountError,
    activate_user,
    create_user,
    deactivate_user,
    set_role,
)
from app.web.templating import CONFIRMED, confirm_page, render

router = APIRouter()


@router.get("/admin")
def admin_home(request: Request, user: AdminUser, session: SessionDep) -> Response:
    job_counts = dict(session.execute(select(Job.status, func.count()).group_by(Job.status)).all())
    context = {"job_counts": job_counts, "recorded": recorded_counts(session)}
    return render(request, "admin/home.html", context, user=user)


@router.get("/admin/users")
def list_users(request: Request, user: AdminUser, session: SessionDep) -> Response:
    users = session.scalars(select(User).order_by(User.email)).all()
    context = {"users": users, "roles": [role.value for role in Role], "error": None}
    return render(request, "admin/users.html", context, user=user)


@router.post("/admin/users")
def add_user(
    user: AdminUser,
    session: SessionDep,
    email: Annotated[str, Form(max_length=320)],
    role: Annotated[Role, Form()],
    password: Annotated[str, Form(max_length=1024)],
) -> RedirectResponse:
    try:
        created = create_user(session, email, password, role)
    except DuplicateAccountError as error:
        raise ApiError(409, "conflict", str(error)) from None
    except AccountError as error:
        raise ApiError(400, "bad_request", str(error)) from None
    session.add(
        AuditLog(user_id=user.id, action="user.create", target=created.email, detail={"role": role})
    )
    session.commit()
    return RedirectResponse("/admin/users", status_code=303)


def _other_account(session: SessionDep, user: User, user_id: int, what: str) -> User:
    """The account `user_id`, not `user`'s own (404 for none, 400 for one's own: `what`)."""
    account = row_or_404(session, User, user_id, "user")
    if account.id == user.id:
        raise ApiError(400, "bad_request", f"you cannot {what}")
    return account


@router.post("/admin/users/{user_id}/deactivate")
def deactivate(
    request: Request,
    user_id: RowId,
    user: AdminUser,
    session: SessionDep,
    confirm: Annotated[str, Form(max_length=8)] = "",
) -> Response:
    """Deactivate an account, once confirmed (`confirm=yes`); before that, the page asking."""
    account = _other_account(session, user, user_id, "deactivate your own account")
    if confirm != CONFIRMED:
        lines = [
            f"{account.email} ({account.role.value}) will no longer be able to log in, and every "
            "login the account has now ends at once.",
            "You can reactivate the account later on this page; it then logs in afresh.",
        ]
        return confirm_page(request, user, title=f"Deactivate {account.email}?", lines=lines,
                            button="Deactivate", button_id="confirm-deactivate",
                            back="/admin/users")  # fmt: skip
    ended = deactivate_user(session, account)
    session.add(
        AuditLog(
            user_id=user.id,
            action="user.deactivate",
            target=account.email,
            detail={"logins_ended": ended},
        )
    )
    session.commit()
    return RedirectResponse("/admin/users", status_code=303)


@router.post("/admin/users/{user_id}/activate")
def activate(user_id: RowId, user: AdminUser, session: SessionDep) -> RedirectResponse:
    """Reactivate a deactivated account (its old logins stay ended)."""
    account = _other_account(session, user, user_id, "activate your own account")
    activate_user(account)
    session.add(AuditLog(user_id=user.id, action="user.activate", target=account.email))
    session.commit()
    return RedirectResponse("/admin/users", status_code=303)


@router.post("/admin/users/{user_id}/role")
def change_role(
    user_id: RowId, user: AdminUser, session: SessionDep, role: Annotated[Role, Form()]
) -> RedirectResponse:
    """Give another account another role (not one's own: an admin cannot lock themselves out)."""
    account = _other_account(session, user, user_id, "change your own role")
    before = account.role.value
    try:
        set_role(session, account, role)
    except AccountError as error:
        raise ApiError(400, "bad_request", str(error)) from None
    session.add(AuditLog(user_id=user.id, action="user.role", target=account.email,
                         detail={"from": before, "to": role.value}))  # fmt: skip
    session.commit()
    return RedirectResponse("/admin/users", status_code=303)


def recorded_counts(session: SessionDep) -> list[dict[str, object]]:
    """Episodes and frames recorded per game and source (every status)."""
    rows = session.execute(
        select(
            Episode.game, Episode.source, func.count(), func.coalesce(func.sum(Episode.steps), 0)
        )
        .group_by(Episode.game, Episode.source)
        .order_by(Episode.game, Episode.source)
    ).all()
    return [
        {"game": game, "source": source.value, "episodes": count, "frames": int(frames)}
        for game, source, count, frames in rows
    ]


@router.get("/experimenter")
def experimenter_home(request: Request, user: ExperimenterUser, session: SessionDep) -> Response:
    context = {"recorded": recorded_counts(session)}
    return render(request, "experimenter/home.html", context, user=user)
