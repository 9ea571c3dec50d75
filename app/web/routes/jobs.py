"""The jobs API (admins only; 401 anonymous, 403 for experimenters; CSRF as every state-changing
route of a cookie session), and the policies, which experimenters read too (their study form asks
for policy ids; reading them launches nothing):

- `POST /api/jobs` `{"kind": "train_student", "params": {...}}` → 201 `{"id": N}`; parameters
  nest (`{"demos": {"source": "human"}}`) or use dotted keys (`{"demos.source": "human"}`). Bad
  parameters, an unknown kind, or a demo selection matching nothing → 422 `validation_error`
  whose message and `details[].loc` name the field (`["params", "demos"]`).
- `GET /api/jobs[?status=&kind=&parent=&limit=]` → `{"jobs": [...]}`, newest first (no logs).
- `GET /api/jobs/kinds` → `{"kinds": {name: {"description": ..., "params_schema": {...}}}}`.
- `GET /api/jobs/{id}` → the job (`app.jobs.submit.job_dict`: params, demo episode ids,
  progress, result, error, log, ...).
- `POST /api/jobs/{id}/cancel` → the job: a queued job is cancelled at once, a running one is
  asked to stop.
- `GET /api/policies[?game=]` → `{"policies": [...]}`; `GET /api/policies/{id}` → the policy
  (`app.policies.policy_dict`: its file by the path in the store, never the server's); admins
  and experimenters.

The same calls as `humanlike jobs ...` (`app.jobs.submit`); docs/jobs.md is the reference.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select

from app.jobs.kinds import JobParamsError
from app.jobs.submit import cancel_job, job_dict, submit_job
from app.models import AuditLog, Job, JobStatus, Policy
from app.policies import policy_dict
from app.tasks import KINDS
from app.web.deps import AdminUser, ExperimenterUser, SessionDep
from app.web.errors import error_body, row_or_404

router = APIRouter()


class JobRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: str
    params: dict[str, Any] = Field(default_factory=dict)


def _params_error(error: JobParamsError) -> JSONResponse:
    problems = error.problems or [("kind", str(error))]
    details = [
        {"loc": ["kind"] if field == "kind" else ["params", *field.split(".")], "msg": message}
        for field, message in problems
    ]
    return JSONResponse(
        error_body("validation_error", str(error), details=details), status_code=422
    )


@router.post("/api/jobs", status_code=201, response_model=None)
def create_job(
    request: JobRequest, user: AdminUser, session: SessionDep
) -> dict[str, int] | JSONResponse:
    try:
        job = submit_job(session, KINDS, request.kind, request.params, created_by_id=user.id)
    except JobParamsError as error:
        session.rollback()
        return _params_error(error)
    session.add(
        AuditLog(user_id=user.id, action="job.create", target=f"job:{job.id}", detail={
            "kind": job.kind, "demo_episodes": len(job.demo_episode_ids)})
    )  # fmt: skip
    session.commit()
    return {"id": job.id}


@router.get("/api/jobs")
def list_jobs(
    user: AdminUser,
    session: SessionDep,
    status: JobStatus | None = None,
    kind: str | None = None,
    parent: int | None = None,
    limit: int = Query(default=100, ge=1, le=1000),
) -> dict[str, Any]:
    query = select(Job).order_by(Job.id.desc()).limit(limit)
    if status is not None:
        query = query.where(Job.status == status)
    if kind is not None:
        query = query.where(Job.kind == kind)
    if parent is not None:
        query = query.where(Job.parent_id == parent)
    return {"jobs": [job_dict(job, with_log=False) for job in session.scalars(query)]}


@router.get("/api/jobs/kinds")
def list_kinds(user: AdminUser) -> dict[str, Any]:
    return {
        "kinds": {
            name: {
                "description": kind.description,
                "params_schema": kind.params_model.model_json_schema(),
            }
            for name, kind in sorted(KINDS.items())
        }
    }


@router.get("/api/jobs/{job_id}")
def get_job(job_id: int, user: AdminUser, session: SessionDep) -> dict[str, Any]:
    return job_dict(row_or_404(session, Job, job_id, "job"))


@router.post("/api/jobs/{job_id}/cancel")
def cancel(job_id: int, user: AdminUser, session: SessionDep) -> dict[str, Any]:
    job = cancel_job(session, row_or_404(session, Job, job_id, "job"))
    session.add(AuditLog(user_id=user.id, action="job.cancel", target=f"job:{job.id}"))
    session.commit()
    return job_dict(job)


@router.get("/api/policies")
def list_policies(
    user: ExperimenterUser, session: SessionDep, game: str | None = None
) -> dict[str, Any]:
    query = select(Policy).order_by(Policy.id)
    if game is not None:
        query = query.where(Policy.game == game)
    return {"policies": [policy_dict(row) for row in session.scalars(query)]}


@router.get("/api/policies/{policy_id}")
def get_policy(policy_id: int, user: ExperimenterUser, session: SessionDep) -> dict[str, Any]:
    return policy_dict(row_or_404(session, Policy, policy_id, "policy"))
