"""What has been recorded, replays, and the staff watch socket (experimenters and admins).

- `GET /recordings`: the recorded episodes, filtered by the query parameters `game`, `source`,
  `status`, `participant`, `policy` (repeatable) and `since` / `until` (ISO dates, UTC): counts
  per game, source and status (episodes, frames, mean score), then the newest
  `RECORDINGS_LIMIT` episodes with their steps, score and duration, each with a replay link
  (a policy's episodes link to the page filtered to that policy); and export buttons (Minari,
  npz) for the selection (`GET /api/demos/export`, one game at a time, not by policy).
  Filtered to one policy, the page also draws that policy's stored timing beside its
  demonstrators' (`app.web.timing`).
- `GET /recordings/{episode_id}`: one episode and its replay in the browser.
- `WS /ws/watch/{game}`: the play protocol for staff (docs/protocol.md): `replay` plays a
  recorded episode again (its seed and recorded actions through the same session code, with a
  `ReplayActor`); `watch` (admins) lets a trained policy play. Nothing is recorded. (A
  handshake from another site is refused before it gets here: `app.web.middleware`.)
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any
from urllib.parse import urlencode

import numpy as np
from fastapi import APIRouter, Query, Request, WebSocket
from fastapi.responses import Response
from sqlalchemy import func, select
from starlette.concurrency import run_in_threadpool

from app.artifacts import ArtifactError, artifact_store
from app.models import Episode, EpisodeSource, EpisodeStatus, Policy, Role, Step
from app.play import protocol
from app.play.actors import Actor, PolicyActor, ReplayActor
from app.play.conversation import WatchRequest
from app.play.hub import PlayHub
from app.settings import Settings
from app.web.deps import ExperimenterUser, SessionDep
from app.web.errors import ApiError, row_or_404
from app.web.routes.demos import utc
from app.web.routes.play import accept_game_socket
from app.web.templating import render
from app.web.timing import timing_view
from games import GAMES, GameSpec

router = APIRouter()

RECORDINGS_LIMIT = 200


def _filtered(
    query: Any,
    game: list[str],
    source: list[str],
    status: list[str],
    participant: list[int],
    policy: list[int],
    since: datetime | None,
    until: datetime | None,
) -> Any:
    if game:
        query = query.where(Episode.game.in_(game))
    if source:
        query = query.where(Episode.source.in_([_member(EpisodeSource, s) for s in source]))
    if status:
        query = query.where(Episode.status.in_([_member(EpisodeStatus, s) for s in status]))
    if participant:
        query = query.where(Episode.participant_id.in_(participant))
    if policy:
        query = query.where(Episode.policy_id.in_(policy))
    if since is not None:
        query = query.where(Episode.started_at >= since)
    if until is not None:
        query = query.where(Episode.started_at < until)
    return query


def _ids(values: list[str], name: str) -> list[int]:
    """The ids of a filter box: its empty values are no filter (a form sends empty boxes)."""
    try:
        return [int(value) for value in values if value.strip()]
    except ValueError:
        raise ApiError(400, "bad_request", f"{name} takes whole numbers (ids)") from None


def _moment(value: str | None, name: str) -> datetime | None:
    """A filter box's date or time (ISO 8601), None when it was left empty."""
    if value is None or not value.strip():
        return None
    try:
        return datetime.fromisoformat(value.strip())
    except ValueError:
        raise ApiError(
            400, "bad_request", f"{name} takes a date or time such as 2026-12-24"
        ) from None


def _member(enum_class: type[EpisodeSource] | type[EpisodeStatus], value: str) -> Any:
    try:
        return enum_class(value)
    except ValueError:
        known = [member.value for member in enum_class]
        raise ApiError(400, "bad_request", f"unknown {value!r}; known: {known}") from None


def duration_s(episode: Episode) -> float | None:
    if episode.ended_at is None:
        return None
    return max(0.0, (episode.ended_at - episode.started_at).total_seconds())


def _who(episode: Episode) -> str:
    if episode.source == EpisodeSource.BOT:
        return f"bot {episode.bot_name or ''}".strip()
    if episode.source == EpisodeSource.POLICY:
        return f"policy {episode.policy_id}" if episode.policy_id else "policy"
    return "human"


@router.get("/recordings")
def recordings_page(
    request: Request,
    user: ExperimenterUser,
    session: SessionDep,
    game: Annotated[list[str], Query()] = [],  # noqa: B006 (FastAPI reads, never mutates)
    source: Annotated[list[str], Query()] = [],  # noqa: B006
    status: Annotated[list[str], Query()] = [],  # noqa: B006
    participant: Annotated[list[str], Query()] = [],  # noqa: B006
    policy: Annotated[list[int], Query()] = [],  # noqa: B006
    since: str | None = None,
    until: str | None = None,
) -> Response:
    game = [name for name in game if name]
    participants = _ids(participant, "participant")
    start, end = utc(_moment(since, "since")), utc(_moment(until, "until"))
    filters = (game, source, status, participants, policy, start, end)
    groups = session.execute(
        _filtered(
            select(
                Episode.game,
                Episode.source,
                Episode.status,
                func.count(),
                func.coalesce(func.sum(Episode.steps), 0),
                func.avg(Episode.score),
            ),
            *filters,
        )
        .group_by(Episode.game, Episode.source, Episode.status)
        .order_by(Episode.game, Episode.source, Episode.status)
    ).all()
    counts = [
        {
            "game": row[0],
            "source": row[1].value,
            "status": row[2].value,
            "episodes": row[3],
            "frames": int(row[4]),
            "mean_score": row[5],
        }
        for row in groups
    ]
    episodes = list(
        session.scalars(
            _filtered(select(Episode), *filters)
            .order_by(Episode.started_at.desc(), Episode.id)
            .limit(RECORDINGS_LIMIT)
        )
    )
    total = sum(row["episodes"] for row in counts)
    export_statuses = status or [member.value for member in EpisodeStatus]
    exports = {}
    if len(game) == 1 and not policy:
        base: list[tuple[str, Any]] = [("game", game[0])]
        base += [("source", value) for value in source]
        base += [("status", value) for value in export_statuses]
        base += [("participant", value) for value in participants]
        base += [("since", value.isoformat()) for value in (start,) if value]
        base += [("until", value.isoformat()) for value in (end,) if value]
        exports = {
            fmt: "/api/demos/export?" + urlencode([*base, ("format", fmt)])
            for fmt in ("minari", "npz")
        }
    context = {
        "counts": counts,
        "total": total,
        "total_frames": sum(row["frames"] for row in counts),
        "episodes": [
            {"row": episode, "who": _who(episode), "duration_s": duration_s(episode)}
            for episode in episodes
        ],
        "limit": RECORDINGS_LIMIT,
        "exports": exports,
        "timing": timing_view(session.get(Policy, policy[0])) if len(policy) == 1 else None,
        "games": sorted(GAMES),
        "sources": [member.value for member in EpisodeSource],
        "statuses": [member.value for member in EpisodeStatus],
        "selected": {
            "game": game,
            "source": source,
            "status": status,
            "participant": ", ".join(str(value) for value in participants),
            "policy": policy,
            "since": start.date().isoformat() if start else "",
            "until": end.date().isoformat() if end else "",
        },
    }
    return render(request, "recordings/list.html", context, user=user)


@router.get("/recordings/{episode_id}")
def recording_page(
    episode_id: str, request: Request, user: ExperimenterUser, session: SessionDep
) -> Response:
    episode = row_or_404(session, Episode, episode_id, "episode")
    spec = GAMES.get(episode.game)
    problem = replay_problem(episode, spec)
    context = {
        "episode": episode,
        "who": _who(episode),
        "duration_s": duration_s(episode),
        "watch": {"game": episode.game, "mode": "replay", "episode": episode.id},
        "problem": problem,
    }
    return render(request, "recordings/episode.html", context, user=user)


# -- the watch socket ---------------------------------------------------------------------------


def replay_problem(episode: Episode, spec: GameSpec | None) -> str | None:
    """Why an episode cannot be replayed, or None."""
    if spec is None:
        return f"the game {episode.game!r} is not installed"
    if episode.seed is None:
        return "the episode has no recorded seed"
    if episode.game_version != spec.version:
        return (
            f"recorded with {episode.game} {episode.game_version}; this server runs "
            f"{spec.version}, which may not replay it step for step"
        )
    if episode.steps <= 0:
        return "the episode has no recorded steps"
    return None


def load_replay(session: Any, spec: GameSpec, episode_id: str) -> tuple[ReplayActor, int]:
    """The actor and seed that play a recorded episode again; `ProtocolError` if it cannot."""
    episode = session.get(Episode, episode_id)
    if episode is None or episode.game != spec.name:
        raise protocol.ProtocolError(
            "unknown_episode", f"no recorded {spec.name} episode {episode_id[:64]!r}"
        )
    problem = replay_problem(episode, spec)
    rows = session.execute(
        select(Step.action, Step.info).where(Step.episode_id == episode.id).order_by(Step.index)
    ).all()
    if problem is None and not rows:
        problem = "the episode has no recorded steps"
    if problem is not None:
        raise protocol.ProtocolError("not_replayable", problem)
    actions = [_env_action(row.action) for row in rows]
    keys = [list((row.info or {}).get("keys") or []) for row in rows]
    assert episode.seed is not None
    return ReplayActor(actions, name=episode.id, keys=keys), int(episode.seed)


def _env_action(action: Any) -> Any:
    """A stored action (JSON) as the env takes it: continuous actions back to float32."""
    if isinstance(action, list):
        return np.asarray(action, dtype=np.float32)
    return action


def load_policy_actor(
    session: Any, settings: Settings, spec: GameSpec, policy_id: int
) -> PolicyActor:
    from agents.policy import load_policy

    row = session.get(Policy, policy_id)
    if row is None or row.game != spec.name:
        raise protocol.ProtocolError("unknown_policy", f"no trained {spec.name} policy {policy_id}")
    try:
        path = artifact_store(settings, session).local_path(row.path)
    except ArtifactError:
        raise protocol.ProtocolError(
            "policy_unavailable", f"the file of policy {policy_id} is missing"
        ) from None
    try:
        policy = load_policy(path, game=spec.name)
    except (ValueError, KeyError, OSError) as error:
        raise protocol.ProtocolError(
            "policy_unavailable", f"policy {policy_id} cannot be loaded: {error}"
        ) from None
    return PolicyActor(policy, row.name, row.id)


@router.websocket("/ws/watch/{game}")
async def watch_socket(websocket: WebSocket, game: str, user: ExperimenterUser) -> None:
    spec = await accept_game_socket(websocket, game)
    if spec is None:
        return
    is_admin = user.role == Role.ADMIN
    factory = websocket.app.state.session_factory
    settings: Settings = websocket.app.state.settings

    def open_in_thread(message: WatchRequest) -> tuple[Actor, int | None]:
        with factory() as session:
            if isinstance(message, protocol.ReplayMessage):
                return load_replay(session, spec, message.episode)
            if not is_admin:
                raise protocol.ProtocolError("forbidden", "watching a policy needs the admin role")
            return load_policy_actor(session, settings, spec, message.policy), message.seed

    async def opener(message: WatchRequest) -> tuple[Actor, int | None]:
        return await run_in_threadpool(open_in_thread, message)

    hub: PlayHub = websocket.app.state.play_hub
    await hub.watch(websocket, spec, opener)
