"""Studies on the participant side: joining, what the participant sees, answering.

- The seeded and balanced item order: `app.study.order` (`build_order`).
- `join_study(...)`: a participant's assignment, new (201) or resumed (200); refusals are
  `StudyError`s with the protocol's codes. A recruit's resume from a new device needs the
  attempt's own id (`_attempt_proof`), ends the first device's token (kept as
  `replaced_token_hash`, so that device is told `resumed_elsewhere`) and is audit-logged
  (`participant.resume`). So does a resume by the assignment's resume code (`resume_code`,
  shown to the participant, for those whose link carries no attempt id). A study is full once
  `target_participants` of its places are taken (`places_taken`: completed assignments, and
  those whose last answer is younger than `HUMANLIKE_STUDY_PLACE_EXPIRY_S`): joining alone
  takes no place, and an abandoned one is given back.
- `assignment_view(session, assignment)`: the `A` object the participant sees: opaque tokens and
  clip addresses only.
- `answer_item(session, participant, study, body)`: store one answer (once); one whose
  `watched_ms` falls short of the item's clip length (`clip_length_ms`) by more than
  `WATCH_TOLERANCE_MS` is refused `not_watched`, and nothing is stored, so the page plays the
  clip again and the item may be answered then.
- `participant_clips(session, participant_id)`: the clips a participant may fetch, by token:
  those their assignments hold in studies that are open (what the clip route keeps in memory a
  few seconds, `app.web.routes.clips`).
"""

from __future__ import annotations

import hmac
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import ScalarSelect, case, func, or_, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.models import (
    Answer,
    Assignment,
    AuditLog,
    Clip,
    Episode,
    EpisodeStatus,
    Label,
    Participant,
    Study,
    StudyStatus,
    utcnow,
)
from app.play.protocol import ProtocolError
from app.study.errors import StudyError
from app.study.opening import clips_by_source
from app.study.order import build_order, new_opaque, participant_seed

SINGLE_ANSWERS = ["human", "machine"]
PAIRED_ANSWERS = ["left", "right"]
MAX_RESPONSE_MS = 24 * 3600 * 1000
WATCH_TOLERANCE_MS = 250
"""How far `watched_ms` may fall short of the clip's length: the page's timer starts when it
asks the clips to play and stops at their `ended`, and both are rounded to the browser's timer
granularity, which may cut a whole watch by a frame or a few milliseconds."""


def answers_for(study: Study) -> list[str]:
    return PAIRED_ANSWERS if study.design == "paired" else SINGLE_ANSWERS


# -- who is asking ----------------------------------------------------------------------------


@dataclass(frozen=True)
class JoinRequest:
    consent: bool
    prolific_pid: str | None = None
    study_id: str | None = None
    session_id: str | None = None
    worker_id: str | None = None
    assignment_id: str | None = None
    hit_id: str | None = None
    user_agent: str | None = None
    consent_version: str | None = None
    resume_code: str | None = None


@dataclass
class Joined:
    participant: Participant
    assignment: Assignment
    created: bool
    token: str | None
    """A new bearer token for the participant (None when the caller's own is still good)."""


def _same_recruit(session: Session, study: Study, request: JoinRequest) -> Assignment | None:
    conditions = []
    if request.prolific_pid:
        conditions.append(Participant.prolific_pid == request.prolific_pid)
    if request.worker_id:
        conditions.append(Participant.mturk_worker_id == request.worker_id)
    if not conditions:
        return None
    return session.scalar(
        select(Assignment)
        .join(Participant, Assignment.participant_id == Participant.id)
        .where(Assignment.study_id == study.id, or_(*conditions))
        .order_by(Assignment.id)
        .limit(1)
    )


def places_taken(session: Session, study: Study, place_expiry_s: float) -> int:
    """The places of `target_participants` taken in `study`: its completed assignments, and
    those that stored an answer in the last `place_expiry_s` seconds. A join that never
    answers takes none (squatting cannot fill a study), and a participant who answered and
    left gives theirs back once their last answer is that old (they may still come back and go
    on, taking a place again with their next answer)."""
    cutoff = utcnow() - timedelta(seconds=place_expiry_s)
    taken = session.scalar(
        select(func.count(func.distinct(Label.assignment_id)))
        .join(Assignment, Label.assignment_id == Assignment.id)
        .where(
            Assignment.study_id == study.id,
            or_(Assignment.completed_at.is_not(None), Label.created_at >= cutoff),
        )
    )
    return taken or 0


def study_full(session: Session, study: Study, place_expiry_s: float) -> bool:
    """Whether `study` has all the participants it needs (`places_taken`), so that a newcomer
    is turned away, before consenting, with the way back to the recruiter."""
    target = study.target_participants
    return target is not None and places_taken(session, study, place_expiry_s) >= target


def _attempt_proof(participant: Participant, request: JoinRequest) -> str | None:
    """How a join from a new device shows it is the recruit's own attempt, or None: the
    recruiter's per-attempt id in its link, as stored at the first join (Prolific's
    `SESSION_ID` with the same `PROLIFIC_PID`, MTurk's `assignmentId` with the same
    `workerId`). A recruiting id alone is no proof: anyone may learn one."""
    attempts = [
        ("session_id", request.prolific_pid, participant.prolific_pid, request.session_id,
         participant.prolific_session_id),
        ("assignment_id", request.worker_id, participant.mturk_worker_id, request.assignment_id,
         participant.mturk_assignment_id),
    ]  # fmt: skip
    for name, recruit, stored_recruit, attempt, stored_attempt in attempts:
        if (
            recruit
            and recruit == stored_recruit
            and attempt
            and stored_attempt
            and secrets.compare_digest(attempt.encode(), stored_attempt.encode())
        ):
            return name
    return None


RESUME_ALPHABET = "0123456789ABCDEFGHJKMNPQRSTVWXYZ"
"""Crockford's base 32: no I, L, O or U, so that a code read off a screen is typed back right
(`normalise_resume_code` reads I and L as 1, O as 0)."""
RESUME_DIGITS = 12
"""60 bits: guessing one among a study's codes at the join limit of one address
(`HUMANLIKE_JOINS_PER_WINDOW`) would take longer than any study is open."""


def resume_code(secret_key: str, assignment_token: str) -> str:
    """The resume code of the assignment `assignment_token`, as `XXXX-XXXX-XXXX`: an HMAC of
    its token under the service's secret key, so that it is stored nowhere, names nothing and
    cannot be made without the key."""
    digest = hmac.new(secret_key.encode(), b"resume:" + assignment_token.encode(), "sha256")
    bits = int.from_bytes(digest.digest()[:8], "big") >> (64 - 5 * RESUME_DIGITS)
    digits = "".join(
        RESUME_ALPHABET[(bits >> (5 * place)) & 31] for place in reversed(range(RESUME_DIGITS))
    )
    return "-".join(digits[start : start + 4] for start in range(0, RESUME_DIGITS, 4))


def normalise_resume_code(text: str) -> str:
    """`text` as typed (any case, spaces and dashes, I/L for 1 and O for 0) in the shape
    `resume_code` gives; what is left over is kept, so that it matches no code."""
    kept = "".join(text.upper().split()).replace("-", "")
    kept = kept.translate(str.maketrans({"I": "1", "L": "1", "O": "0"}))
    return "-".join(kept[start : start + 4] for start in range(0, len(kept), 4))


def assignment_by_resume_code(
    session: Session, study: Study, code: str, secret_key: str
) -> Assignment | None:
    """The assignment of `study` whose resume code is `code` (as typed), else None. Every
    assignment's code is made and compared in constant time: codes are stored nowhere."""
    wanted = normalise_resume_code(code).encode()
    found = None
    for assignment_id, token in session.execute(
        select(Assignment.id, Assignment.token).where(Assignment.study_id == study.id)
    ):
        if hmac.compare_digest(resume_code(secret_key, token).encode(), wanted):
            found = assignment_id
    return session.get(Assignment, found) if found is not None else None


def _resume(
    session: Session, study: Study, earlier: Assignment, by: str, token_hash: str, new_token: str
) -> Joined:
    """`earlier` resumed on the caller's device, shown to be its owner `by` an attempt id or
    the resume code: a new token for this device, the first device's ended (and told so),
    written to the audit log."""
    if earlier.completed_at is not None:
        raise StudyError(409, "already_completed", "you have already completed this study")
    participant = session.get_one(Participant, earlier.participant_id)
    participant.replaced_token_hash = participant.token_hash
    participant.token_hash = token_hash
    session.add(
        AuditLog(
            action="participant.resume",
            target=study.name,
            detail={"participant": participant.id, "assignment": earlier.id, "by": by},
        )
    )
    session.flush()
    return Joined(participant, earlier, created=False, token=new_token)


def join_study(
    session: Session,
    study: Study,
    caller: Participant | None,
    request: JoinRequest,
    new_token: str,
    token_hash: str,
    *,
    place_expiry_s: float,
    secret_key: str = "",
) -> Joined:
    """The caller's assignment in `study` (the caller commits). `new_token`/`token_hash` are used
    when a participant is made or a resumed one needs a token for this device; `secret_key`
    makes the resume codes (`resume_code`) a join may carry."""
    if not request.consent:
        raise StudyError(400, "consent_required", "a participant must consent to take part")
    if caller is not None:
        mine = session.scalar(
            select(Assignment).where(
                Assignment.study_id == study.id, Assignment.participant_id == caller.id
            )
        )
        if mine is not None:
            return Joined(caller, mine, created=False, token=None)
    if study.status != StudyStatus.OPEN:
        raise StudyError(409, "study_not_open", "this study is not open")
    if (request.resume_code or "").strip():  # a blank code is none
        coded = (
            assignment_by_resume_code(session, study, request.resume_code or "", secret_key)
            if secret_key
            else None
        )
        if coded is None:
            raise StudyError(
                409,
                "resume_refused",
                "this resume code is not one of this study's: check it against the one your "
                "first device shows, or leave it empty to take part afresh",
            )
        return _resume(session, study, coded, "resume_code", token_hash, new_token)
    earlier = _same_recruit(session, study, request)
    if earlier is not None:
        if earlier.completed_at is not None:
            raise StudyError(409, "already_completed", "you have already completed this study")
        proof = _attempt_proof(session.get_one(Participant, earlier.participant_id), request)
        if proof is None:
            raise StudyError(
                409,
                "resume_refused",
                "this Prolific or MTurk id already takes part in this study on another device: "
                "go on there, or open the study from the recruiting site's link again",
            )
        return _resume(session, study, earlier, proof, token_hash, new_token)
    taken = session.scalar(
        select(func.count()).select_from(Assignment).where(Assignment.study_id == study.id)
    )
    if study_full(session, study, place_expiry_s):
        raise StudyError(409, "study_full", "this study has all the participants it needs")
    token: str | None = None
    if caller is not None and caller.consent_at is not None:
        participant = caller
    else:
        participant = Participant(
            token_hash=token_hash,
            consent_at=utcnow(),
            consent_version=request.consent_version,
            user_agent=request.user_agent,
        )
        token = new_token
        session.add(participant)
    participant.prolific_pid = request.prolific_pid or participant.prolific_pid
    participant.prolific_study_id = request.study_id or participant.prolific_study_id
    participant.prolific_session_id = request.session_id or participant.prolific_session_id
    participant.mturk_worker_id = request.worker_id or participant.mturk_worker_id
    participant.mturk_assignment_id = request.assignment_id or participant.mturk_assignment_id
    participant.mturk_hit_id = request.hit_id or participant.mturk_hit_id
    session.flush()
    number = taken or 0
    seed = participant_seed(study.seed, number)
    order = build_order(study, clips_by_source(session, study), number, seed)
    assignment = Assignment(
        study_id=study.id,
        participant_id=participant.id,
        seed=seed,
        order=order,
        token=new_opaque(),
    )
    session.add(assignment)
    try:
        session.flush()
    except IntegrityError:
        session.rollback()
        raise StudyError(409, "conflict", "joined twice at once; try again") from None
    return Joined(participant, assignment, created=True, token=token)


# -- what the participant sees ----------------------------------------------------------------


def clip_address(token: str) -> str:
    return f"/clips/{token}.mp4"


def _answered_positions(session: Session, assignment: Assignment) -> set[int]:
    return set(session.scalars(select(Label.position).where(Label.assignment_id == assignment.id)))


def completion(study: Study, assignment: Assignment) -> dict[str, Any] | None:
    if assignment.completed_at is None:
        return None
    return {"code": study.completion_code, "redirect": study.completion_url}


def _next(order: Sequence[Any], answered: set[int]) -> int:
    return next((index for index in range(len(order)) if index not in answered), len(order))


def _practice(session: Session, study: Study, assignment: Assignment) -> dict[str, Any] | None:
    if not study.practice:
        return None
    done = False
    if assignment.played_episode_id is not None:
        status = session.scalar(
            select(Episode.status).where(Episode.id == assignment.played_episode_id)
        )
        done = status is not None and status != EpisodeStatus.RUNNING
    return {"game": study.game, "done": done}


def _mark_completed(session: Session, assignment: Assignment, answered: set[int]) -> None:
    if assignment.completed_at is None and len(answered) >= len(assignment.order):
        assignment.completed_at = utcnow()
        session.flush()


def assignment_view(session: Session, study: Study, assignment: Assignment) -> dict[str, Any]:
    answered = _answered_positions(session, assignment)
    _mark_completed(session, assignment, answered)
    clip_ids = {clip_id for entry in assignment.order for clip_id in entry["clips"]}
    tokens = {
        clip_id: token
        for clip_id, token in session.execute(
            select(Clip.id, Clip.token).where(Clip.id.in_(clip_ids))
        )
    }
    items = [
        {
            "item": entry["item"],
            "clips": [clip_address(tokens[clip_id]) for clip_id in entry["clips"]],
            "answered": index in answered,
        }
        for index, entry in enumerate(assignment.order)
    ]
    return {
        "assignment": assignment.token,
        "practice": _practice(session, study, assignment),
        "question": (study.config or {}).get("question") or "",
        "answers": answers_for(study),
        "items": items,
        "next": _next(assignment.order, answered),
        "completion": completion(study, assignment),
    }


class AnswerBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    item: str = Field(min_length=1, max_length=64)
    answer: str = Field(min_length=1, max_length=16)
    comment: str = Field(default="", max_length=2000)
    response_ms: int | None = Field(default=None, ge=0, le=MAX_RESPONSE_MS)
    watched_ms: int | None = Field(default=None, ge=0, le=MAX_RESPONSE_MS)


def clip_length_ms(study: Study, clip_ids: Sequence[int]) -> ScalarSelect[float]:
    """How long the item of `clip_ids` plays, as a scalar subquery: its longest clip's frames
    over its rate (a paired item's two play together), or the study's `clip_seconds` for a clip
    without a rate (NULL when no clip matches)."""
    length = case(
        (Clip.fps > 0, 1000.0 * Clip.frames / Clip.fps), else_=1000.0 * study.clip_seconds
    )
    return select(func.max(length)).where(Clip.id.in_(clip_ids)).scalar_subquery()


def _answered_and_length(
    session: Session, study: Study, assignment: Assignment, clip_ids: Sequence[int] | None
) -> tuple[set[int], float | None]:
    """The assignment's answered positions and, given `clip_ids`, how long their item plays
    (`clip_length_ms`), in one query: an answer asks for both, and each query is a round trip
    (docs/benchmarks.md, "Answers on PostgreSQL")."""
    if clip_ids is None:
        return _answered_positions(session, assignment), None
    rows = session.execute(
        select(Label.position, clip_length_ms(study, clip_ids)).where(
            Label.assignment_id == assignment.id
        )
    ).all()
    lengths = [length for _, length in rows if length is not None]
    return {position for position, _ in rows}, (
        float(lengths[0]) if lengths else 1000.0 * study.clip_seconds
    )


def stored_answer(study: Study, answer: str) -> Answer:
    """A paired study's `left` is stored as `human` (the left clip picked as the human one)."""
    if study.design == "paired":
        return Answer.HUMAN if answer == "left" else Answer.MACHINE
    return Answer(answer)


def shown_answer(study: Study, answer: Answer) -> str:
    if study.design == "paired":
        return "left" if answer == Answer.HUMAN else "right"
    return answer.value


def answer_item(
    session: Session, study: Study, assignment: Assignment, body: AnswerBody
) -> dict[str, Any]:
    """Store one answer (the caller commits); `{"next": k, "completion": ...}`."""
    position = next(
        (index for index, entry in enumerate(assignment.order) if entry["item"] == body.item),
        None,
    )
    if position is None:
        raise StudyError(404, "no_such_item", "no such item in your assignment")
    allowed = answers_for(study)
    if body.answer not in allowed:
        raise StudyError(
            422, "validation_error", f"answer: one of {allowed}, not {body.answer[:16]!r}"
        )
    if study.status != StudyStatus.OPEN:
        raise StudyError(409, "study_not_open", "this study is not open")
    entry = assignment.order[position]
    clip_ids = entry["clips"]
    # Answered once: the unique (assignment, position) refuses a second row, so no query asks
    # first (one round trip fewer per answer, and no window between the check and the insert).
    # The clip's length is read with the answered positions, after the insert: an answer
    # watched too short is refused then, and the caller's rollback stores nothing.
    label = Label(
        assignment_id=assignment.id,
        clip_id=clip_ids[0],
        clip_right_id=clip_ids[1] if len(clip_ids) > 1 else None,
        position=position,
        item=entry["item"],
        answer=stored_answer(study, body.answer),
        comment=body.comment,
        response_ms=body.response_ms,
        watched_ms=body.watched_ms,
    )
    session.add(label)
    try:
        session.flush()
    except IntegrityError:
        session.rollback()
        raise StudyError(409, "already_answered", "this item has been answered already") from None
    answered, length = _answered_and_length(
        session, study, assignment, clip_ids if body.watched_ms is not None else None
    )
    if body.watched_ms is not None and length is not None:
        if body.watched_ms < length - WATCH_TOLERANCE_MS:
            session.rollback()
            raise StudyError(
                422,
                "not_watched",
                f"the clip was watched {body.watched_ms} ms of {round(length)} ms: "
                "answer once it has played to its end",
            )
    _mark_completed(session, assignment, answered)
    return {"next": _next(assignment.order, answered), "completion": completion(study, assignment)}


@dataclass(frozen=True, slots=True)
class ClipFile:
    """What serving a clip needs of its row: the artifact's name and its SHA-256 (None for a
    row written before clips were hashed)."""

    path: str
    sha256: str | None


def participant_clips(session: Session, participant_id: int) -> dict[str, ClipFile]:
    """The clips `participant_id` may fetch, by token: those their assignments hold in studies
    that are open (a closed study's items can no longer be answered, so its clips are no longer
    served to its participants; staff still see them). Two queries whichever clip is asked for:
    what is read depends on the participant alone, never on the token."""
    orders = session.scalars(
        select(Assignment.order)
        .join(Study, Study.id == Assignment.study_id)
        .where(Assignment.participant_id == participant_id, Study.status == StudyStatus.OPEN)
    ).all()
    clip_ids = {clip_id for order in orders for entry in order for clip_id in entry["clips"]}
    rows = session.execute(
        select(Clip.token, Clip.path, Clip.sha256).where(Clip.id.in_(clip_ids))
    ).all()
    return {row.token: ClipFile(row.path, row.sha256) for row in rows}


def practice_assignment(session: Session, participant_id: int, token: str, game: str) -> int:
    """The id of the caller's assignment `token` whose practice game is `game` (the play
    `start` message's `assignment`). Refused with the play protocol's codes: `unknown_assignment`
    (not the caller's, a study without practice or not open), `wrong_game` (another game)."""
    row = session.execute(
        select(Assignment.id, Study.game, Study.practice, Study.status)
        .join(Study, Study.id == Assignment.study_id)
        .where(Assignment.token == token, Assignment.participant_id == participant_id)
    ).one_or_none()
    if row is None or not row.practice or row.status != StudyStatus.OPEN:
        raise ProtocolError(
            "unknown_assignment", "no open study assignment of yours has a practice game"
        )
    if row.game != game:
        raise ProtocolError(
            "wrong_game", f"this practice game is {row.game}: play it on /ws/play/{row.game}"
        )
    return int(row.id)
