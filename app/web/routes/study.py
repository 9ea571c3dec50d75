"""Studies, the participant's side (public routes; docs/study.md).

Identity: the participant cookie (the session's `participant_id`, as on the play page), or
`Authorization: Bearer TOKEN` for a client without cookies (the token `join` answered).

- `GET /s/{slug}`: the study page (consent, instructions, practice, the items, the code). The
  consent text is the study's, or the service's (`HUMANLIKE_CONSENT_TEXT`) when it has none.
  A full study (`study_full`) tells a newcomer so instead of asking for consent, with a link to
  the study's `return_url` when it has one.
  `PROLIFIC_PID`, `STUDY_ID`, `SESSION_ID` and MTurk's `workerId`, `assignmentId`, `hitId` in
  its URL are handed to the page, which sends them with the consent.
- `POST /api/s/{slug}/join` → 201 `{"token", "assignment": A}` (and the cookie), 200 when the
  participant already has an assignment (resume). 400 `consent_required`, 404 `no_such_study`,
  409 `study_not_open` / `already_completed` / `study_full` / `resume_refused` (a Prolific or
  MTurk id that takes part already, without the attempt's `SESSION_ID` or `assignmentId` as
  stored; or a `resume_code` that is none of the study's). One client address may join
  `HUMANLIKE_JOINS_PER_WINDOW` times per `HUMANLIKE_JOINS_WINDOW_S` (refused joins count too);
  beyond that 429 `rate_limited` with `Retry-After`.
- `GET /api/s/{slug}/assignment` → `A` (404 `no_assignment` before joining; 409
  `resumed_elsewhere` with a token that a resume on another device ended, here and on answers).
- `POST /api/s/{slug}/answers` → 201 `{"next", "completion"}`; 409 `already_answered`, 404
  `no_such_item`, 422 for a bad body, 422 `not_watched` for a `watched_ms` short of the clip's
  length (nothing stored: the item may be answered once watched).

Nothing here names a clip's source: items and clips are opaque random tokens. The clip route
(`app.web.routes.clips`) serves a participant the clips of their own assignments in open
studies only: it knows the caller as `caller_id` does (`clip_caller_key`, without a query) and
asks `caller_clips` once per caller and a few seconds.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db import one_writer
from app.models import Assignment, Participant, Study, StudyStatus
from app.settings import Settings
from app.study.assignments import (
    AnswerBody,
    ClipFile,
    JoinRequest,
    answer_item,
    assignment_view,
    join_study,
    participant_clips,
    resume_code,
    study_full,
)
from app.study.studies import StudyError
from app.web.deps import PUBLIC, SessionDep, SettingsDep
from app.web.errors import ApiError
from app.web.limits import SlidingWindowLimiter, client_address, rate_limited
from app.web.routes.play import INSTRUCTIONS, ParticipantCreate, url_identifiers
from app.web.security import hash_token, new_token
from app.web.templating import render
from games import GAMES

router = APIRouter(dependencies=[PUBLIC])


class JoinBody(ParticipantCreate):
    """A join answers the same consent and recruiting ids as a new participant does, and may
    carry the resume code of an assignment begun on another device (an extension)."""

    resume_code: str | None = Field(default=None, max_length=32)


def participant_view(
    session: Session, study: Study, assignment: Assignment, settings: Settings
) -> dict[str, Any]:
    """`A` as the participant gets it: `assignment_view`, and (an extension) the assignment's
    `resume_code`, for going on from another device."""
    view = assignment_view(session, study, assignment)
    view["resume_code"] = resume_code(settings.resolved_secret_key(), assignment.token)
    return view


def _bearer_token(request: Request) -> str | None:
    """The token of an `Authorization: Bearer TOKEN` header, else None."""
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def caller(request: Request, session: Session) -> Participant | None:
    """The participant of the bearer token, else of the session cookie; None for a stranger."""
    token = _bearer_token(request)
    if token is not None:
        return session.scalar(
            select(Participant).where(Participant.token_hash == hash_token(token))
        )
    participant_id = request.session.get("participant_id")
    return session.get(Participant, participant_id) if participant_id else None


def caller_id(request: Request, session: Session) -> int | None:
    """The id of `caller`'s participant; a cookie's id is taken as it is (it is signed), without
    a query, for the checks that look it up in the assignments anyway."""
    token = _bearer_token(request)
    if token is not None:
        return session.scalar(
            select(Participant.id).where(Participant.token_hash == hash_token(token))
        )
    participant_id = request.session.get("participant_id")
    return participant_id if isinstance(participant_id, int) else None


def clip_caller_key(request: Request) -> tuple[str, int | str] | None:
    """Who `caller_id` would find, known without the database, for the clip route to keep the
    caller's clips by: the bearer token's hash (the token wins, as in `caller_id`), else the
    cookie's participant id; None for a stranger, whom no clip is served."""
    token = _bearer_token(request)
    if token is not None:
        return ("token", hash_token(token))
    participant_id = request.session.get("participant_id")
    return ("participant", participant_id) if isinstance(participant_id, int) else None


def caller_clips(request: Request, session: Session) -> dict[str, ClipFile]:
    """The clips the caller may fetch, by token (`participant_clips` of `caller_id`); none for
    a stranger or an ended token. What it reads depends on the caller alone."""
    participant_id = caller_id(request, session)
    return {} if participant_id is None else participant_clips(session, participant_id)


def study_or_404(session: Session, slug: str) -> Study:
    study = session.scalar(select(Study).where(Study.name == slug[:128]))
    if study is None or study.status == StudyStatus.DRAFT:
        raise ApiError(404, "no_such_study", "there is no such study")
    return study


def _mine(session: Session, request: Request, study: Study) -> Assignment:
    """The caller's assignment in `study`; 404 `no_assignment` before joining, 409
    `resumed_elsewhere` for a token that a resume on another device ended."""
    participant = caller(request, session)
    token = _bearer_token(request)
    if participant is None and token is not None and _replaced(session, token):
        raise ApiError(
            409,
            "resumed_elsewhere",
            "this assignment was resumed on another device, which ended this device's token: "
            "go on there, or open the study from the recruiting site's link again",
        )
    assignment = (
        session.scalar(
            select(Assignment).where(
                Assignment.study_id == study.id, Assignment.participant_id == participant.id
            )
        )
        if participant is not None
        else None
    )
    if assignment is None:
        raise ApiError(404, "no_assignment", "join the study first")
    return assignment


def _replaced(session: Session, token: str) -> bool:
    """Whether `token` is one that a resume on another device ended."""
    hashed = hash_token(token)
    found = session.scalar(
        select(Participant.id).where(Participant.replaced_token_hash == hashed).limit(1)
    )
    return found is not None


def study_and_mine(session: Session, request: Request, slug: str) -> tuple[Study, Assignment]:
    """The study and the caller's assignment in it, in one query: every answer asks for both,
    and each query is a round trip (and, on a busy server, a wait for a pool connection and the
    interpreter's lock). When the query finds nothing, the separate lookups say why, with the
    same errors as `study_or_404` and `_mine`."""
    token = _bearer_token(request)
    participant_id = request.session.get("participant_id")
    if token is not None or isinstance(participant_id, int):
        query = (
            select(Study, Assignment)
            .join(Assignment, Assignment.study_id == Study.id)
            .where(Study.name == slug[:128], Study.status != StudyStatus.DRAFT)
        )
        if token is not None:
            query = query.join(Participant, Participant.id == Assignment.participant_id).where(
                Participant.token_hash == hash_token(token)
            )
        else:
            query = query.where(Assignment.participant_id == participant_id)
        row = session.execute(query).one_or_none()
        if row is not None:
            return row[0], row[1]
    study = study_or_404(session, slug)
    return study, _mine(session, request, study)


def consent_text(study: Study, settings: Settings) -> str:
    """What participants agree to: the study's consent text, else (empty or blank) the
    service's, so that nobody ticks "I agree" with nothing to agree to."""
    return study.consent_text.strip() or settings.consent_text


def _game_keys(game: str) -> list[str]:
    """The key names the practice game's key map understands (none for an unknown game)."""
    spec = GAMES.get(game)
    if spec is None:
        return []
    try:
        return sorted(spec.make_key_map().keys)
    except NotImplementedError:
        return []


def _full_for(session: Session, request: Request, study: Study, settings: Settings) -> bool:
    """Whether the page turns the caller away before consent: the study is full
    (`study_full`) and the caller holds no assignment in it (who does goes on)."""
    if not study_full(session, study, settings.study_place_expiry_s):
        return False
    participant_id = caller_id(request, session)
    mine = (
        session.scalar(
            select(Assignment.id).where(
                Assignment.study_id == study.id, Assignment.participant_id == participant_id
            )
        )
        if participant_id is not None
        else None
    )
    return mine is None


@router.get("/s/{slug}")
def study_page(request: Request, slug: str, session: SessionDep, settings: SettingsDep) -> Response:
    """The study page; its consent text is the study's, or the service's
    (`HUMANLIKE_CONSENT_TEXT`) for a study that has none (`consent_text`)."""
    study = study_or_404(session, slug)
    identifiers = url_identifiers(request)
    is_open = study.status == StudyStatus.OPEN
    context: dict[str, Any] = {
        "slug": study.name,
        "title": study.title,
        "open": is_open,
        "full": is_open and _full_for(session, request, study, settings),
        "return_url": (study.config or {}).get("return_url"),
        "consent_text": consent_text(study, settings),
        "instructions": study.instructions,
        "practice": study.practice,
        "game": study.game,
        "keys": _game_keys(study.game),
        "gamepad": study.game == "racer",
        "game_instructions": INSTRUCTIONS.get(study.game, ""),
        "identifiers": identifiers,
    }
    return render(request, "study/participant.html", context)


@router.post("/api/s/{slug}/join")
def join(
    request: Request, slug: str, body: JoinBody, session: SessionDep, settings: SettingsDep
) -> JSONResponse:
    limiter: SlidingWindowLimiter = request.app.state.join_limiter
    wait_s = limiter.take(client_address(request))
    if wait_s > 0:
        raise rate_limited(wait_s, "too many study joins from this address")
    study = study_or_404(session, slug)
    participant = caller(request, session)
    token = new_token()
    with one_writer(session):
        try:
            joined = join_study(
                session,
                study,
                participant,
                JoinRequest(
                    consent=body.consent,
                    prolific_pid=body.prolific_pid,
                    study_id=body.study_id,
                    session_id=body.session_id,
                    worker_id=body.worker_id,
                    assignment_id=body.assignment_id,
                    hit_id=body.hit_id,
                    user_agent=(request.headers.get("user-agent") or "")[:512] or None,
                    consent_version=settings.consent_version,
                    resume_code=body.resume_code,
                ),
                token,
                hash_token(token),
                place_expiry_s=settings.study_place_expiry_s,
                secret_key=settings.resolved_secret_key(),
            )
        except StudyError as error:
            session.rollback()
            raise ApiError(error.status, error.code, error.message) from None
        presented = request.headers.get("authorization", "").partition(" ")[2].strip()
        handed = joined.token or presented
        if not handed:
            # A participant known by the cookie alone: a fresh token for a client without cookies.
            handed = token
            joined.participant.token_hash = hash_token(token)
        session.commit()
    request.session["participant_id"] = joined.participant.id
    answer = {
        "token": handed,
        "assignment": participant_view(session, study, joined.assignment, settings),
    }
    session.commit()
    return JSONResponse(answer, status_code=201 if joined.created else 200)


@router.get("/api/s/{slug}/assignment")
def assignment(
    request: Request, slug: str, session: SessionDep, settings: SettingsDep
) -> dict[str, Any]:
    study, mine = study_and_mine(session, request, slug)
    view = participant_view(session, study, mine, settings)
    session.commit()
    return view


@router.post("/api/s/{slug}/answers")
def answer(request: Request, slug: str, body: AnswerBody, session: SessionDep) -> JSONResponse:
    study, mine = study_and_mine(session, request, slug)
    with one_writer(session):
        try:
            outcome = answer_item(session, study, mine, body)
        except StudyError as error:
            session.rollback()
            raise ApiError(error.status, error.code, error.message) from None
        session.commit()
    return JSONResponse(outcome, status_code=201)
