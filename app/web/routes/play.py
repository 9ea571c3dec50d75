"""Participants play: the play page, the play socket and anonymous participants (all public).

- `GET /play/{game}`: the page (consent screen first, then instructions, countdown, the frame on
  a canvas with score, time and a Stop button beside it, the end screen); an unknown game is a
  404 whose message names the games there are. `PROLIFIC_PID`, `STUDY_ID`,
  `SESSION_ID` and MTurk's `workerId`, `assignmentId`, `hitId` in the URL are handed to the
  page, which sends them along with the consent.
- `POST /api/participants`: `{"consent": true, ...}` creates an anonymous participant, keeps it
  in the session cookie, and answers `{"token": "..."}` for clients without cookies; with
  `"consent": false` it answers 400 `consent_required`, and a consent that is not a JSON
  boolean ("yes", 1) is a 422 naming the field. One client address may create
  `HUMANLIKE_PARTICIPANTS_PER_WINDOW` participants per `HUMANLIKE_PARTICIPANTS_WINDOW_S`
  (refused ones count too); beyond that 429 `rate_limited` with `Retry-After`.
- `WS /ws/play/{game}`: the play protocol (v1, docs/protocol.md); the participant comes from
  `?token=` or else the session cookie.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, StrictBool
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from app.models import Participant
from app.play import protocol
from app.play.hub import Player, PlayHub
from app.web.deps import PUBLIC, SessionDep, SettingsDep
from app.web.errors import ApiError
from app.web.limits import SlidingWindowLimiter, client_address, rate_limited
from app.web.security import hash_token, new_token
from app.web.templating import render
from games import GAMES, GameSpec, no_such_game

router = APIRouter(dependencies=[PUBLIC])

INSTRUCTIONS: dict[str, str] = {
    "apple": "Steer the blue avatar with the arrow keys (or WASD) and collect as many apples as "
    "you can in 30 seconds. An apple that blinks is about to vanish.",
    "gopher": "Move the farmer left and right with the arrow keys and press Space to fill the "
    "holes and bonk the gopher before it eats your carrots.",
    "racer": "Drive round the circuit: ArrowUp accelerates, ArrowDown brakes, ArrowLeft and "
    "ArrowRight steer. A gamepad works too (left stick steers, triggers drive). Stay on the "
    "track and go as far as you can.",
}

URL_IDENTIFIERS: dict[str, str] = {
    "PROLIFIC_PID": "prolific_pid",
    "STUDY_ID": "study_id",
    "SESSION_ID": "session_id",
    "workerId": "worker_id",
    "assignmentId": "assignment_id",
    "hitId": "hit_id",
}
"""URL query parameters a recruiting platform appends, and the body fields they travel in."""


def url_identifiers(request: Request) -> dict[str, str]:
    """The recruiting platform's ids in the page's URL (`URL_IDENTIFIERS`), by body field, each
    cut to 64 characters, for the page to send back when it creates the participant."""
    return {
        field: request.query_params[name][:64]
        for name, field in URL_IDENTIFIERS.items()
        if request.query_params.get(name)
    }


Identifier = Annotated[str | None, Field(default=None, max_length=64)]


class ParticipantCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    consent: StrictBool
    """Only JSON `true` consents (`false`: 400 `consent_required`; "yes", 1, null: 422)."""
    prolific_pid: Identifier = None
    study_id: Identifier = None
    session_id: Identifier = None
    worker_id: Identifier = None
    assignment_id: Identifier = None
    hit_id: Identifier = None


def game_or_404(game: str) -> GameSpec:
    spec = GAMES.get(game)
    if spec is None:
        raise ApiError(404, "unknown_game", no_such_game(game))
    return spec


def _known_keys(spec: GameSpec) -> list[str]:
    try:
        return sorted(spec.make_key_map().keys)
    except NotImplementedError:
        return []


@router.get("/play/{game}")
def play_page(request: Request, game: str, session: SessionDep, settings: SettingsDep) -> Response:
    spec = game_or_404(game)
    participant_id = request.session.get("participant_id")
    participant = session.get(Participant, participant_id) if participant_id else None
    identifiers = url_identifiers(request)
    context = {
        "game": spec.name,
        "fps": spec.fps,
        "duration_s": spec.duration_s,
        "keys": _known_keys(spec),
        "gamepad": spec.name == "racer",
        "instructions": INSTRUCTIONS.get(spec.name, ""),
        "consent_text": settings.consent_text,
        "consented": bool(participant and participant.consent_at),
        "identifiers": identifiers,
    }
    return render(request, "play.html", context)


@router.post("/api/participants")
def create_participant(
    request: Request, body: ParticipantCreate, session: SessionDep, settings: SettingsDep
) -> JSONResponse:
    limiter: SlidingWindowLimiter = request.app.state.participant_limiter
    wait_s = limiter.take(client_address(request))
    if wait_s > 0:
        raise rate_limited(wait_s, "too many new participants from this address")
    if not body.consent:
        raise ApiError(400, "consent_required", "a participant must consent before playing")
    token = new_token()
    participant = Participant(
        token_hash=hash_token(token),
        consent_at=datetime.now(UTC),
        consent_version=settings.consent_version,
        prolific_pid=body.prolific_pid,
        prolific_study_id=body.study_id,
        prolific_session_id=body.session_id,
        mturk_worker_id=body.worker_id,
        mturk_assignment_id=body.assignment_id,
        mturk_hit_id=body.hit_id,
        user_agent=(request.headers.get("user-agent") or "")[:512] or None,
    )
    session.add(participant)
    session.commit()
    request.session["participant_id"] = participant.id
    return JSONResponse({"token": token}, status_code=201)


def _find_player(websocket: WebSocket) -> Player:
    token = websocket.query_params.get("token")
    with websocket.app.state.session_factory() as session:
        if token:
            participant = session.scalar(
                select(Participant).where(Participant.token_hash == hash_token(token))
            )
        else:
            participant_id = websocket.session.get("participant_id")
            participant = session.get(Participant, participant_id) if participant_id else None
        if participant is None:
            return Player(participant_id=None, consented=False)
        return Player(
            participant_id=participant.id,
            consented=participant.consent_at is not None,
            address=client_address(websocket),
        )


async def accept_game_socket(websocket: WebSocket, game: str) -> GameSpec | None:
    """Accept a game's socket (`/ws/play/{game}`, `/ws/watch/{game}`) and find its game; a
    socket for no game is told `unknown_game` and closed (None)."""
    await websocket.accept()
    spec = GAMES.get(game)
    if spec is None:
        error = protocol.error_message("unknown_game", f"no game {game[:40]!r}")
        await websocket.send_text(protocol.dumps(error))
        await websocket.close(protocol.CLOSE_POLICY, "unknown_game")
    return spec


@router.websocket("/ws/play/{game}")
async def play_socket(websocket: WebSocket, game: str) -> None:
    spec = await accept_game_socket(websocket, game)
    if spec is None:
        return
    player = await run_in_threadpool(_find_player, websocket)
    hub: PlayHub = websocket.app.state.play_hub
    await hub.serve(websocket, spec, player)
