"""Studies, the experimenter's side (experimenters and admins; session cookie and CSRF).

JSON API (docs/study.md):

- `POST /api/studies` (`app.study.studies.StudyCreate`) → 201 `{"slug", "status": "draft"}`;
  409 `slug_taken`; 422 naming the field.
- `GET /api/studies` → `{"studies": [...]}`; `GET /api/studies/{slug}`: counts only while open,
  the sources after close (an unblinding, audit-logged); `GET /api/studies/templates`.
- `POST /api/studies/{slug}/open`: one step of opening (record the bots and policies, render the
  clips, open); 200 `{"slug", "status": "open"}` once open, else 202 with `"status"`
  (`recording`, `rendering`) and `"progress"` (call again to go on).
- `POST /api/studies/{slug}/close` → `{"slug", "status": "closed"}`.
- `GET /api/studies/{slug}/export/{labels|summary|participants}.csv`: 409 `study_open` unless
  closed; audit-logged.

Pages: `/experimenter/studies` (the list), `/experimenter/studies/new` (the form),
`/experimenter/studies/{slug}` (the study: opening progress, counts while open, results after
close, with the CSV links).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from app.jobs.kinds import JobParamsError
from app.models import StudyStatus
from app.study import exports
from app.study.studies import (
    TEMPLATES,
    StudyCreate,
    StudyError,
    advance_open,
    audit,
    close_study,
    create_study,
    get_study,
    list_studies,
    study_dict,
)
from app.web.deps import ExperimenterUser, SessionDep
from app.web.errors import ApiError

router = APIRouter()


def api_error(error: StudyError) -> ApiError:
    return ApiError(error.status, error.code, error.message)


def params_error(error: JobParamsError) -> JSONResponse:
    details = [{"loc": ["body", *loc.split(".")], "msg": msg} for loc, msg in error.problems]
    body = {"error": {"code": "validation_error", "message": str(error), "details": details}}
    return JSONResponse(body, status_code=422)


@router.post("/api/studies")
def create(body: StudyCreate, user: ExperimenterUser, session: SessionDep) -> Response:
    try:
        study = create_study(session, body, user.id)
    except StudyError as error:
        raise api_error(error) from None
    except JobParamsError as error:
        return params_error(error)
    audit(session, user.id, "study.create", study)
    session.commit()
    return JSONResponse({"slug": study.name, "status": study.status.value}, status_code=201)


@router.get("/api/studies")
def index(user: ExperimenterUser, session: SessionDep) -> dict[str, Any]:
    return {
        "studies": [
            {
                "slug": study.name,
                "title": study.title,
                "game": study.game,
                "design": study.design,
                "status": study.status.value,
                "url": f"/s/{study.name}",
            }
            for study in list_studies(session)
        ]
    }


@router.get("/api/studies/templates")
def templates(user: ExperimenterUser) -> dict[str, Any]:
    return {"templates": TEMPLATES}


@router.get("/api/studies/{slug}")
def show(slug: str, user: ExperimenterUser, session: SessionDep) -> dict[str, Any]:
    try:
        study = get_study(session, slug)
    except StudyError as error:
        raise api_error(error) from None
    described = study_dict(session, study)
    if study.status == StudyStatus.CLOSED:
        audit(session, user.id, "unblind", study, view="api")
        session.commit()
    return described


@router.post("/api/studies/{slug}/open")
def open_(slug: str, user: ExperimenterUser, session: SessionDep) -> Response:
    try:
        study = get_study(session, slug)
        step = advance_open(session, study, user.id)
    except StudyError as error:
        session.rollback()
        raise api_error(error) from None
    except JobParamsError as error:
        session.rollback()
        raise ApiError(409, "open_failed", str(error)) from None
    session.commit()
    body = {"slug": study.name, **step}
    return JSONResponse(body, status_code=200 if step["status"] == "open" else 202)


@router.post("/api/studies/{slug}/close")
def close(slug: str, user: ExperimenterUser, session: SessionDep) -> dict[str, Any]:
    try:
        study = get_study(session, slug)
        close_study(session, study, user.id)
    except StudyError as error:
        raise api_error(error) from None
    session.commit()
    return {"slug": study.name, "status": study.status.value}


@router.get("/api/studies/{slug}/export/{name}.csv")
def export(slug: str, name: str, user: ExperimenterUser, session: SessionDep) -> Response:
    try:
        study = get_study(session, slug)
        text = exports.export_csv(session, study, name, user.id)
    except StudyError as error:
        raise api_error(error) from None
    session.commit()
    return Response(
        text,
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="{study.name}-{name}.csv"'},
    )
