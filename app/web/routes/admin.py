"""Staff landing pages and account administration.

- `GET /admin` (admin): who is logged in, and what the job queue holds.
- `GET /admin/users` (admin): the accounts; `POST /admin/users` (admin, form `email`, `role`,
  `password`, `csrf_token`) adds one (400 naming the problem, 409 for a taken e-mail).
- `GET /experimenter` (experimenter or admin): the experimenter's landing page.

The training and study pages of later issues hang below these.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Form, Request
from fastapi.responses import RedirectResponse, Response
from sqlalchemy import func, select

from app.models import AuditLog, Job, Role, User
from app.web.deps import AdminUser, ExperimenterUser, SessionDep
from app.web.errors import ApiError
from app.web.security import AccountError, DuplicateAccountError, create_user
from app.web.templating import render

router = APIRouter()


@router.get("/admin")
def admin_home(request: Request, user: AdminUser, session: SessionDep) -> Response:
    job_counts = dict(session.execute(select(Job.status, func.count()).group_by(Job.status)).all())
    return render(request, "admin/home.html", {"job_counts": job_counts}, user=user)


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


@router.get("/experimenter")
def experimenter_home(request: Request, user: ExperimenterUser) -> Response:
    return render(request, "experimenter/home.html", user=user)
