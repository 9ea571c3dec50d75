"""Studies, the experimenter's side (experimenters and admins; session cookie and CSRF).

JSON API (docs/study.md):

- `POST /api/studies` (`app.study.studies.StudyCreate`) → 201 `{"slug", "status": "draft"}`;
  409 `slug_taken`; 422 naming the field.
- `GET /api/studies` → `{"studies": [...]}`; `GET /api/studies/{slug}`: counts only while open,
  the sources after close (an unblinding, audit-logged); `GET /api/studies/templates`.
- `POST /api/studies/{slug}/open`: one step of opening (record the bots and policies, render the
  clips, open); 200 `{"slug", "status": "open"}` once open, else 202 with `"status"`
  (`recording`, `rendering`) and `"progress"` (call again to go on); 409 `too_many_clips` for a
  study of more clips than `HUMANLIKE_STUDY_OPEN_MAX_CLIPS`.
- `POST /api/studies/{slug}/close` → `{"slug", "status": "closed"}`.
- `GET /api/studies/{slug}/export/{labels|summary|participants|behaviour|themes|ranking|plan}.csv`:
  409 `study_open` unless closed; audit-logged.
- `GET /api/studies/plan?design=…&difference=…` (`app.study.planning.PlanQuery`): the sample-size
  plan the new-study form shows as its fields change; 422 naming the field.
- `GET /api/leaderboard/{game}.csv`: the game's agents by humanness ratio over its closed studies
  the caller may see (`app.study.leaderboard`), an export of each, audit-logged.

A study is its creator's and the admins': the list holds only those an experimenter created,
and every call and page on another experimenter's study answers 404 `no_such_study`
(`app.study.studies.get_study` with the user).

Pages: `/experimenter/studies` (the list), `/experimenter/studies/new` (the form),
`/experimenter/studies/{slug}` (the study: its participants' link in full and the one for
Prolific, opening progress, counts while open, results after close, with the CSV links and
every clip to preview under its source's label),
`/experimenter/studies/{slug}/jobs/{id}` (a job the study's opening queued, read-only: its
status and progress, for the experimenter, to whom the console's job pages are closed),
`/experimenter/leaderboard/{game}` (the game's leaderboard over its closed studies, linked from
the list; `/experimenter/leaderboard` goes to the first game).
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from fastapi import APIRouter, Form, Query, Request
from fastapi.responses import JSONResponse, RedirectResponse, Response

from app.jobs.kinds import JobParamsError
from app.models import StudyStatus
from app.study import exports
from app.study.labels import study_results
from app.study.leaderboard import METHOD, closed_studies, leaderboard
from app.study.opening import (
    advance_open,
    clips_by_source,
    close_study,
    open_refusal,
    opening_job,
)
from app.study.planning import PlanError, PlanQuery, plan_study
from app.study.studies import (
    TEMPLATES,
    StudyCreate,
    StudyError,
    audit,
    counts,
    create_study,
    get_study,
    list_studies,
    study_dict,
)
from app.study.themes import themes_panel
from app.tasks import KINDS
from app.web.deps import ExperimenterUser, SessionDep, SettingsDep
from app.web.errors import ApiError
from app.web.routes.study import consent_text
from app.web.templating import CONFIRMED, confirm_page, render
from games import GAMES, no_such_game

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
            for study in list_studies(session, user)
        ]
    }


@router.get("/api/studies/templates")
def templates(user: ExperimenterUser) -> dict[str, Any]:
    return {"templates": TEMPLATES}


@router.get("/api/studies/plan")
def plan(query: Annotated[PlanQuery, Query()], user: ExperimenterUser) -> Response:
    """The sample-size plan of a study of this shape (`app.study.planning.plan_study`)."""
    try:
        return JSONResponse(plan_study(query))
    except PlanError as error:
        details = [{"loc": ["query", error.field], "msg": str(error)}]
        message = f"{error.field}: {error}"
        body = {"error": {"code": "validation_error", "message": message, "details": details}}
        return JSONResponse(body, status_code=422)


@router.get("/api/studies/{slug}")
def show(slug: str, user: ExperimenterUser, session: SessionDep) -> dict[str, Any]:
    try:
        study = get_study(session, slug, user)
    except StudyError as error:
        raise api_error(error) from None
    described = study_dict(session, study)
    if study.status == StudyStatus.CLOSED:
        audit(session, user.id, "unblind", study, view="api")
        session.commit()
    return described


@router.post("/api/studies/{slug}/open")
def open_(
    slug: str, user: ExperimenterUser, session: SessionDep, settings: SettingsDep
) -> Response:
    try:
        study = get_study(session, slug, user)
        step = advance_open(session, study, user.id, KINDS, max_clips=settings.study_open_max_clips)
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
        study = get_study(session, slug, user)
        close_study(session, study, user.id)
    except StudyError as error:
        raise api_error(error) from None
    session.commit()
    return {"slug": study.name, "status": study.status.value}


@router.get("/api/studies/{slug}/export/{name}.csv")
def export(slug: str, name: str, user: ExperimenterUser, session: SessionDep) -> Response:
    try:
        study = get_study(session, slug, user)
        text = exports.export_csv(session, study, name, user.id)
    except StudyError as error:
        raise api_error(error) from None
    session.commit()
    return Response(
        text,
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="{study.name}-{name}.csv"'},
    )


def known_game(game: str) -> str:
    if game not in GAMES:
        raise ApiError(404, "unknown_game", no_such_game(game[:32]))
    return game


@router.get("/api/leaderboard/{game}.csv")
def leaderboard_export(game: str, user: ExperimenterUser, session: SessionDep) -> Response:
    text = exports.export_leaderboard(session, known_game(game), user)
    session.commit()
    return Response(
        text,
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="leaderboard-{game}.csv"'},
    )


# -- pages --------------------------------------------------------------------------------------


def _number(value: float | None, digits: int = 3) -> str:
    """A table cell: empty for a missing value (NaN, None), else rounded."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}g}" if abs(value) < 1e-3 and value else f"{round(value, digits)}"


CHART_BAR_W = 48
CHART_HEIGHT = 220
CHART_TOP = 10
CHART_BASE = 190


def _y(rate: float) -> float:
    return round(CHART_BASE - rate * (CHART_BASE - CHART_TOP), 1)


def _interval(cells: dict[str, Any], name: str) -> str:
    """`value (low–high)`, or the value alone without an interval, or empty."""
    value, low, high = (_number(cells.get(key)) for key in (name, f"{name}_low", f"{name}_high"))
    return f"{value} ({low}–{high})" if value and low and high else value


def behaviour_view(judge: dict[str, Any], labels: list[tuple[str, str]]) -> list[dict[str, Any]]:
    """The judge's behaviour statistics as the page's table: per statistic, a row per source
    (in the results' order) with its quantiles and its distances from the human demos."""
    groups = []
    for statistic in judge.get("statistics") or []:
        rows, unit = [], ""
        for label, kind in labels:
            cells = (judge["behaviour"].get(label) or {}).get(statistic)
            if cells is None:
                continue
            unit = cells.get("unit") or unit
            rows.append(
                {
                    "label": label,
                    "kind": kind,
                    "count": cells.get("values") or 0,
                    **{q: _number(cells.get(q)) for q in ("q05", "q25", "q50", "q75", "q95")},
                    "wasserstein": _interval(cells, "wasserstein"),
                    "jensen_shannon": _interval(cells, "jensen_shannon"),
                }
            )
        groups.append({"statistic": statistic, "unit": unit, "rows": rows})
    return groups


def results_view(session: Any, study: Any) -> dict[str, Any]:
    """`study_results` laid out for the study page: formatted cells and the bar chart."""
    results = study_results(session, study)
    sources = []
    bars = []
    for index, row in enumerate(results["sources"]):
        sources.append(
            {
                "label": row.source.name,
                "kind": row.source.source.value,
                "score_max": _number(row.score["max"]),
                "score_min": _number(row.score["min"]),
                "score_avg": _number(row.score["average"]),
                "score_std": _number(row.score["std"]),
                "k": row.judged_human,
                "n": row.n,
                "rate": _number(row.rate),
                "low": _number(row.wilson_low),
                "high": _number(row.wilson_high),
                "p_half": _number(row.p_vs_half),
                "p_human": _number(row.p_vs_human),
                "ratio": _number(row.humanness_ratio),
                "median_ms": _number(row.median_response_ms, 0),
                "needed": "" if row.participants_needed is None else row.participants_needed,
                "judge_rate": _number(row.judge_rate),
                "judge_low": _number(row.judge_low),
                "judge_high": _number(row.judge_high),
                "comments": row.comments,
            }
        )
        x = 50 + index * (CHART_BAR_W + 24)
        rate = row.rate if math.isfinite(row.rate) else 0.0
        ci = None
        if math.isfinite(row.wilson_low) and math.isfinite(row.wilson_high):
            ci = (_y(row.wilson_low), _y(row.wilson_high))
        bars.append(
            {
                "label": row.source.name[:12],
                "x": x,
                "w": CHART_BAR_W,
                "y": _y(rate),
                "h": round(CHART_BASE - _y(rate), 1),
                "cx": x + CHART_BAR_W // 2,
                "ci": ci,
            }
        )
    participants = [
        {
            "participant": row.participant,
            "prolific_pid": row.prolific_pid,
            "answers": row.answers,
            "hit_rate": _number(row.hit_rate),
            "false_alarm_rate": _number(row.false_alarm_rate),
            "d_prime": _number(row.d_prime),
            "criterion": _number(row.criterion),
            "excluded": "yes" if row.excluded else "",
        }
        for row in results["participants"]
    ]
    judge = results.get("judge")
    correlation = (judge or {}).get("spearman")
    by_id = {row.source.id: row.source for row in results["sources"]}
    ranking = [
        {
            "rank": row.rank,
            "label": by_id[row.source].name,
            "kind": by_id[row.source].source.value,
            "wins": row.wins,
            "comparisons": row.comparisons,
            "strength": _number(row.strength),
            "strength_low": _number(row.strength_low),
            "strength_high": _number(row.strength_high),
            "p": _number(row.p_vs_human),
            "p_low": _number(row.p_low),
            "p_high": _number(row.p_high),
            "rank_low": row.rank_low,
            "rank_high": row.rank_high,
        }
        for row in results["ranking"]
    ]
    labels = [(row.source.name, row.source.source.value) for row in results["sources"]]
    return {
        "sources": sources,
        "behaviour": [] if judge is None else behaviour_view(judge, labels),
        "judge": None
        if judge is None
        else {
            "job": judge["job"],
            "window_s": _number(judge.get("window_s")),
            "rho": None if correlation is None else _number(correlation["rho"]),
            "p_value": None if correlation is None else _number(correlation["p_value"]),
            "n": None if correlation is None else correlation["sources"],
        },
        "participants": participants,
        "excluded": results["excluded"],
        "kappa": _number(results["fleiss_kappa"]),
        "human_rate": _number(results["human_rate"]),
        "answers": results["answers"],
        "ranking": ranking,
        "chart": {
            "width": 60 + len(bars) * (CHART_BAR_W + 24),
            "height": CHART_HEIGHT,
            "base": CHART_BASE,
            "half": _y(0.5),
            "bars": bars,
        },
    }


PROLIFIC_QUERY = (
    "PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
)
"""Prolific's placeholders: it puts each participant's ids in their study link."""


def study_links(request: Request, study: Any) -> dict[str, str]:
    """The participants' link in full (at the address this page was reached at, so one that
    works from elsewhere), and the same link with Prolific's placeholders, to paste there."""
    participant = f"{str(request.base_url).rstrip('/')}/s/{study.name}"
    return {"participant": participant, "prolific": f"{participant}?{PROLIFIC_QUERY}"}


def clip_previews(session: Any, study: Any) -> list[dict[str, str]]:
    """Every clip of a closed study with its source's label, for staff to watch what the panel
    judged. Only after close: while open the page shows counts only (docs/study.md, "Double-blind
    rules"), as even unlabelled clips in the study's order would tell their sources apart."""
    labels = {source.id: source.name for source in study.sources}
    return [
        {"label": labels[source_id], "url": f"/clips/{clip.token}.mp4"}
        for source_id, clips in clips_by_source(session, study).items()
        for clip in clips
    ]


@router.get("/experimenter/studies")
def studies_page(request: Request, user: ExperimenterUser, session: SessionDep) -> Response:
    studies = [study_dict(session, study) for study in list_studies(session, user)]
    return render(request, "experimenter/studies.html", {"studies": studies}, user=user)


@router.get("/experimenter/leaderboard")
def leaderboard_index(user: ExperimenterUser) -> Response:
    """The leaderboard of the first game (each page links the others)."""
    return RedirectResponse(f"/experimenter/leaderboard/{sorted(GAMES)[0]}", status_code=303)


@router.get("/experimenter/leaderboard/{game}")
def leaderboard_page(
    game: str, request: Request, user: ExperimenterUser, session: SessionDep
) -> Response:
    """The game's agents ranked by humanness ratio over its closed studies that the user may
    see (`app.study.leaderboard`): per-source results of each, so an unblinding of each,
    audit-logged."""
    studies = closed_studies(session, known_game(game), user)
    agents = [
        {
            "rank": agent.rank,
            "name": agent.name,
            "kind": agent.kind,
            "ratio": _number(agent.ratio),
            "low": _number(agent.low),
            "high": _number(agent.high),
            "tau2": _number(agent.tau2),
            "studies": [
                {
                    "slug": row.study,
                    "design": row.design,
                    "label": row.label,
                    "k": row.judged_human,
                    "n": row.n,
                    "ratio": _number(row.ratio),
                    "low": _number(row.low),
                    "high": _number(row.high),
                }
                for row in agent.studies
            ],
        }
        for agent in leaderboard(session, studies)
    ]
    for study in studies:
        audit(session, user.id, "unblind", study, view="leaderboard")
    session.commit()
    context = {
        "game": game,
        "games": sorted(GAMES),
        "agents": agents,
        "studies": [study.name for study in studies],
        "method": METHOD,
    }
    return render(request, "experimenter/leaderboard.html", context, user=user)


@router.get("/experimenter/studies/new")
def new_study_page(request: Request, user: ExperimenterUser) -> Response:
    """The form of a new study (static/study_new.js posts it to `POST /api/studies`)."""
    context = {"games": sorted(GAMES)}
    return render(request, "experimenter/study_new.html", context, user=user)


@router.get("/experimenter/studies/{slug}")
def study_page(
    slug: str, request: Request, user: ExperimenterUser, session: SessionDep, settings: SettingsDep
) -> Response:
    """Status and counts, and the consent text participants agree to (the study's, or the
    service's when it has none); while a draft, the opening's progress; after close, the results
    (an unblinding, audit-logged)."""
    try:
        study = get_study(session, slug, user)
    except StudyError as error:
        raise api_error(error) from None
    described = study_dict(session, study)
    context: dict[str, Any] = {
        "study": described,
        "opening": described.get("opening"),
        "open_error": open_refusal(
            request.query_params.get("error", ""), study, settings.study_open_max_clips
        ),
        "results": None,
        "previews": [],
        "themes": None,
        "consent_text": consent_text(study, settings),
        "consent_is_the_services": not study.consent_text.strip(),
        "links": study_links(request, study),
    }
    if study.status == StudyStatus.CLOSED:
        context["results"] = results_view(session, study)
        context["previews"] = clip_previews(session, study)
        context["themes"] = themes_panel(session, study, KINDS, user.id)
        audit(session, user.id, "unblind", study, view="page")
        session.commit()
    return render(request, "experimenter/study.html", context, user=user)


@router.get("/experimenter/studies/{slug}/jobs/{job_id}")
def opening_job_page(
    slug: str, job_id: int, request: Request, user: ExperimenterUser, session: SessionDep
) -> Response:
    """A job the study's opening queued, read-only (status, progress, error): the console's job
    pages are the admins', and an experimenter follows only their own study's jobs (404 for any
    other, as for no job)."""
    try:
        study = get_study(session, slug, user)
        job = opening_job(session, study, job_id)
    except StudyError as error:
        raise api_error(error) from None
    context = {"study": {"slug": study.name, "title": study.title}, "job": job}
    return render(request, "experimenter/job.html", context, user=user)


@router.post("/experimenter/studies/{slug}/open")
def open_page(
    slug: str, user: ExperimenterUser, session: SessionDep, settings: SettingsDep
) -> Response:
    """One step of opening (as `POST /api/studies/{slug}/open`), then back to the study page."""
    where = f"/experimenter/studies/{slug}"
    try:
        study = get_study(session, slug, user)
        advance_open(session, study, user.id, KINDS, max_clips=settings.study_open_max_clips)
    except StudyError as error:
        session.rollback()
        if error.status == 404:
            raise api_error(error) from None
        return RedirectResponse(f"{where}?error={error.code}", status_code=303)
    except JobParamsError:
        session.rollback()
        return RedirectResponse(f"{where}?error=open_failed", status_code=303)
    session.commit()
    return RedirectResponse(where, status_code=303)


@router.post("/experimenter/studies/{slug}/close")
def close_page(
    request: Request,
    slug: str,
    user: ExperimenterUser,
    session: SessionDep,
    confirm: Annotated[str, Form(max_length=8)] = "",
) -> Response:
    """Close the study once confirmed (`confirm=yes`); before that, the page asking (closing
    cannot be undone)."""
    try:
        study = get_study(session, slug, user)
        if confirm != CONFIRMED and study.status == StudyStatus.OPEN:
            done = counts(session, study)
            lines = [
                "Nobody can join it or answer any more once it is closed: "
                f"{done['participants']} participants have given {done['answers']} answers "
                f"({done['completed']} completed).",
                "The results, with the source of every clip, are shown once it is closed. "
                "A closed study cannot be opened again.",
            ]
            return confirm_page(request, user, title=f"Close the study {study.name}?",
                                lines=lines, button="Close the study", button_id="confirm-close",
                                back=f"/experimenter/studies/{slug}")  # fmt: skip
        close_study(session, study, user.id)
    except StudyError as error:
        raise api_error(error) from None
    session.commit()
    return RedirectResponse(f"/experimenter/studies/{slug}", status_code=303)
