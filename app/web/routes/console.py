"""The admin console: launch jobs, follow them, and look at the policies they made (admins only,
but for the list of policies, which experimenters read too).

Pages (rendered from `app/web/templates/console/`, scripts in `static/console.js`):

- `GET /console`: redirects to the job list.
- `GET /console/jobs`: the jobs, newest first, with live progress bars and statuses (the page
  polls `GET /console/jobs.json` every second), and a launch link per job kind.
- `GET /console/launch/{kind}`: the launch form of a kind, generated from its pydantic parameter
  model (`app.web.job_forms`); it posts `{"kind", "params"}` to `POST /api/jobs` with the
  `X-CSRF-Token` header and shows a 422's problems next to the fields they name. A nested
  `demos` group gets a demo picker showing how many episodes and frames the selection matches.
- `GET /console/jobs/{id}`: one job: parameters, live progress, log tail, learning curve (SVG,
  drawn in the browser from `progress.curve`), result, the policy it made, cancel
  (`POST /api/jobs/{id}/cancel`) and retry (the same kind and parameters, `POST /api/jobs`).
- `GET /console/policies`, `GET /console/policies/{id}`: the trained policies; a policy's page
  shows its metrics as a score table, lets the admin watch it play live (the `watch` message of
  `/ws/watch/{game}`, see docs/protocol.md; not recorded), draws its stored timing beside its
  demonstrators' (`app.web.timing`) and downloads its file (`GET /console/policies/{id}/file`).
  Experimenters see the list read-only (their study form asks for policy ids), without the
  links to the jobs and a policy's page, which stay the admins'.

JSON for the pages:

- `GET /console/jobs.json`: `{"jobs": [summary, ...]}` (the newest 100); `GET
  /console/jobs/{id}.json`: one job's summary plus `params`, `result`, `error`, `log`, `curve`
  and `policy_id`. A summary's `fraction` is `progress.fraction`, else `done / total` (or the
  sleep kind's `elapsed_s / total_s`), and 1 once the job succeeded.
- `GET /console/demos/count?game=apple&source=bot&status=completed`: `{"game", "episodes": n,
  "frames": n, "frames_needed": n | null, "warning": str | null}` for a demo selection
  (`app.demos.select_episodes`: the filters of `GET /api/demos/export` plus `bot`, `policy` and
  `exclude_practice`, the fields of a job's `demos.*`; status defaults to completed).
  `frames_needed` is what the measured data-size curves say a student of the game needs
  (`agents.pipelines.data_sizes`, null for a game without curves) and `warning` says so when
  the selection holds fewer; the launch form of a kind that trains students
  (`STUDENT_KINDS`) shows it under the demo picker.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, RedirectResponse, Response
from sqlalchemy import select

from agents.pipelines.data_sizes import frames_needed, shortfall_warning
from app.artifacts import ArtifactError, artifact_store
from app.jobs.kinds import JobKind
from app.models import AuditLog, Job, JobStatus, Policy, User
from app.tasks import KINDS
from app.web.deps import AdminUser, ExperimenterUser, SessionDep, SettingsDep
from app.web.errors import ApiError, row_or_404
from app.web.job_forms import form_for, kind_summary
from app.web.routes.demos import DemoSelectionQuery, selected_episodes
from app.web.templating import render
from app.web.timing import timing_view
from games import GAMES

router = APIRouter()

JOB_LIST_LIMIT = 100
STUDENT_KINDS = frozenset({"train_student", "sweep_alpha", "train_gail"})
"""Kinds that train students on the demo selection: their demo picker warns of too few frames."""
FINAL_STATUSES = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})
SCORE_COLUMNS = ("max", "min", "average", "std")
SCORE_ALIASES = {"mean": "average", "avg": "average"}


def _kinds() -> Mapping[str, JobKind]:
    return KINDS


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def job_fraction(job: Job) -> float:
    """How far a job is, 0..1, from its progress (see the module docstring)."""
    if job.status == JobStatus.SUCCEEDED:
        return 1.0
    progress = job.progress or {}
    fraction = _number(progress.get("fraction"))
    if fraction is None:
        for done_key, total_key in (("done", "total"), ("elapsed_s", "total_s")):
            done, total = _number(progress.get(done_key)), _number(progress.get(total_key))
            if done is not None and total:
                fraction = done / total
                break
    return min(1.0, max(0.0, fraction or 0.0))


def _iso(moment: datetime | None) -> str | None:
    return moment.isoformat() if moment else None


def job_summary(job: Job, creators: dict[int, str] | None = None) -> dict[str, Any]:
    progress = job.progress or {}
    return {
        "id": job.id,
        "kind": job.kind,
        "status": job.status.value,
        "final": job.status in FINAL_STATUSES,
        "fraction": round(job_fraction(job), 4),
        "phase": progress.get("phase"),
        "done": progress.get("done"),
        "total": progress.get("total"),
        "unit": progress.get("unit"),
        "steps_per_second": progress.get("steps_per_second"),
        "created_at": _iso(job.created_at),
        "started_at": _iso(job.started_at),
        "finished_at": _iso(job.finished_at),
        "created_by": (creators or {}).get(job.created_by_id or 0),
        "cancel_requested": job.cancel_requested,
        "error": (job.error or "").strip().splitlines()[-1:] or None,
    }


def _creators(session: Any, jobs: list[Job]) -> dict[int, str]:
    ids = {job.created_by_id for job in jobs if job.created_by_id is not None}
    if not ids:
        return {}
    return dict(session.execute(select(User.id, User.email).where(User.id.in_(ids))).all())


def _policy_of(session: Any, job: Job) -> Policy | None:
    return session.scalar(select(Policy).where(Policy.job_id == job.id).order_by(Policy.id))


def job_detail(session: Any, job: Job) -> dict[str, Any]:
    policy = _policy_of(session, job)
    curve = (job.progress or {}).get("curve")
    return {
        **job_summary(job, _creators(session, [job])),
        "params": job.params,
        "result": job.result,
        "error": job.error,
        "log": getattr(job, "log", None),
        "curve": curve if isinstance(curve, list) else [],
        "demo_episodes": len(job.demo_episode_ids or []),
        "policy_id": policy.id if policy else None,
    }


@router.get("/console")
def console_home(_user: AdminUser) -> RedirectResponse:
    return RedirectResponse("/console/jobs", status_code=303)


@router.get("/console/jobs")
def jobs_page(request: Request, user: AdminUser, session: SessionDep) -> Response:
    jobs = list(session.scalars(select(Job).order_by(Job.id.desc()).limit(JOB_LIST_LIMIT)))
    creators = _creators(session, jobs)
    context = {
        "jobs": [job_summary(job, creators) for job in jobs],
        "kinds": sorted(_kinds()),
    }
    return render(request, "console/jobs.html", context, user=user)


@router.get("/console/jobs.json")
def jobs_json(_user: AdminUser, session: SessionDep) -> dict[str, Any]:
    jobs = list(session.scalars(select(Job).order_by(Job.id.desc()).limit(JOB_LIST_LIMIT)))
    creators = _creators(session, jobs)
    return {"jobs": [job_summary(job, creators) for job in jobs]}


@router.get("/console/jobs/{job_id}.json")
def job_json(job_id: int, _user: AdminUser, session: SessionDep) -> dict[str, Any]:
    return job_detail(session, row_or_404(session, Job, job_id, "job"))


@router.get("/console/jobs/{job_id}")
def job_page(job_id: int, request: Request, user: AdminUser, session: SessionDep) -> Response:
    job = row_or_404(session, Job, job_id, "job")
    context = {"job": job_detail(session, job), "kinds": sorted(_kinds())}
    return render(request, "console/job.html", context, user=user)


@router.get("/console/launch/{kind}")
def launch_page(kind: str, request: Request, user: AdminUser) -> Response:
    kinds = _kinds()
    if kind not in kinds:
        raise ApiError(404, "not_found", f"no job kind {kind!r}; known: {sorted(kinds)}")
    model = kinds[kind].params_model
    context = {
        "kind": kind,
        "kinds": sorted(kinds),
        "summary": getattr(kinds[kind], "description", "") or kind_summary(model),
        "groups": form_for(model),
        "games": sorted(GAMES),
        "trains_students": kind in STUDENT_KINDS,
    }
    return render(request, "console/launch.html", context, user=user)


class DemoCountQuery(DemoSelectionQuery):
    """`GET /console/demos/count`'s query: the export's selection plus the filters of a job's
    `demos.*` that the export has not."""

    bot: str | None = None
    policy: int | None = None
    exclude_practice: bool = False


@router.get("/console/demos/count")
def demo_count(
    _user: AdminUser, session: SessionDep, selection: Annotated[DemoCountQuery, Query()]
) -> dict[str, Any]:
    game = selection.game
    episodes = selected_episodes(
        session,
        selection,
        bot_name=selection.bot or None,
        policy_id=selection.policy,
        exclude_practice=selection.exclude_practice,
    )
    frames = sum(episode.steps for episode in episodes)
    needed = frames_needed(game)
    return {
        "game": game,
        "episodes": len(episodes),
        "frames": frames,
        "frames_needed": None if needed is None else needed.frames,
        "warning": shortfall_warning(game, frames),
    }


# -- policies -----------------------------------------------------------------------------------


def _temperature(policy: Policy) -> Any:
    for source in (policy.params or {}, policy.metrics or {}):
        for key in ("temperature", "T", "tau"):
            if source.get(key) is not None:
                return source[key]
    return None


def _demo_count(policy: Policy, job: Job | None) -> int | None:
    if job is not None and job.demo_episode_ids:
        return len(job.demo_episode_ids)
    for source in (policy.params or {}, policy.metrics or {}):
        for key in ("demo_episode_ids", "human_episode_ids", "episode_ids"):
            if isinstance(source.get(key), list):
                return len(source[key])
        for key in ("demo_episodes", "demos", "episodes"):
            if _number(source.get(key)) is not None:
                return int(source[key])
    return None


def score_rows(metrics: Any, prefix: str = "", depth: int = 0) -> list[dict[str, Any]]:
    """The score tables in a policy's metrics: every mapping holding at least two of Max, Min,
    Average (or mean) and Std, as rows `{"name", "max", "min", "average", "std", ...}`."""
    if not isinstance(metrics, dict) or depth > 3:
        return []
    columns = {SCORE_ALIASES.get(key.lower(), key.lower()): value for key, value in metrics.items()}
    found = [column for column in SCORE_COLUMNS if _number(columns.get(column)) is not None]
    if len(found) >= 2:
        row: dict[str, Any] = {"name": prefix or "score"}
        row.update({column: columns.get(column) for column in SCORE_COLUMNS})
        row["episodes"] = columns.get("episodes") or columns.get("n")
        return [row]
    rows: list[dict[str, Any]] = []
    for key, value in metrics.items():
        rows.extend(score_rows(value, f"{prefix}.{key}" if prefix else str(key), depth + 1))
    return rows


def other_metrics(metrics: Any) -> list[tuple[str, Any]]:
    """Top-level metrics that are plain values (steps, wall seconds, ...)."""
    if not isinstance(metrics, dict):
        return []
    return [
        (str(key), value)
        for key, value in metrics.items()
        if isinstance(value, str | int | float | bool) or value is None
    ]


def policy_row(policy: Policy, jobs: dict[int, Job]) -> dict[str, Any]:
    job = jobs.get(policy.job_id or 0)
    rows = score_rows(policy.metrics)
    return {
        "id": policy.id,
        "name": policy.name,
        "game": policy.game,
        "algorithm": policy.algorithm,
        "alpha": policy.alpha,
        "temperature": _temperature(policy),
        "teacher_id": policy.teacher_id,
        "job_id": policy.job_id,
        "demo_count": _demo_count(policy, job),
        "scores": rows,
        "score": rows[0] if rows else None,
        "created_at": policy.created_at,
    }


@router.get("/console/policies")
def policies_page(request: Request, user: ExperimenterUser, session: SessionDep) -> Response:
    """The trained policies, for admins and, read-only, for experimenters (whose study form asks
    for policy ids): their rows without the links to the admins' pages (jobs, a policy's own)."""
    policies = list(session.scalars(select(Policy).order_by(Policy.id.desc())))
    job_ids = {policy.job_id for policy in policies if policy.job_id is not None}
    jobs = {job.id: job for job in session.scalars(select(Job).where(Job.id.in_(job_ids)))}
    context = {"policies": [policy_row(policy, jobs) for policy in policies]}
    return render(request, "console/policies.html", context, user=user)


@router.get("/console/policies/{policy_id}")
def policy_page(policy_id: int, request: Request, user: AdminUser, session: SessionDep) -> Response:
    policy = row_or_404(session, Policy, policy_id, "policy")
    job = session.get(Job, policy.job_id) if policy.job_id else None
    spec = GAMES.get(policy.game)
    context = {
        "policy": policy_row(policy, {job.id: job} if job else {}),
        "params": policy.params or {},
        "metrics": other_metrics(policy.metrics),
        "timing": timing_view(policy),
        "watch": {
            "game": policy.game,
            "mode": "watch",
            "policy": policy.id,
            "playable": spec is not None,
        },
    }
    return render(request, "console/policy.html", context, user=user)


@router.get("/console/policies/{policy_id}/file")
def policy_file(
    policy_id: int, user: AdminUser, session: SessionDep, settings: SettingsDep
) -> FileResponse:
    policy = row_or_404(session, Policy, policy_id, "policy")
    try:
        path = artifact_store(settings, session).local_path(policy.path)
    except ArtifactError:
        raise ApiError(404, "not_found", f"the file of policy {policy_id} is missing") from None
    session.add(
        AuditLog(user_id=user.id, action="policy.download", target=str(policy.id), detail={})
    )
    session.commit()
    return FileResponse(
        path, media_type="application/octet-stream", filename=Path(policy.path).name
    )
