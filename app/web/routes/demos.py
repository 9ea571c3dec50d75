"""Demonstration downloads for experimenters and admins (never public).

- `GET /api/demos/export?game=apple&source=human&format=npz|minari` (experimenter or admin):
  the selected episodes (`app.demos.select_episodes`; repeatable `source`, `status` (default
  completed), `participant` and `episode`, and `since` / `until` as ISO dates) as one `.npz`
  file, or as a zip of the Minari dataset directory (unzip it and point `MINARI_DATASETS_PATH`
  at it). 404 `no_demos` when nothing matches; a `participant` outside the id columns' range
  (`app.web.deps.RowId`) is a 422 naming it. Every download is written to the audit log.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse
from sqlalchemy.orm import Session
from starlette.background import BackgroundTask

from app.demos import DemoError, export_minari, export_npz, load_demos, select_episodes
from app.models import AuditLog, Episode
from app.web.deps import ExperimenterUser, RowId, SessionDep
from app.web.errors import ApiError

router = APIRouter()


def utc(moment: datetime | None) -> datetime | None:
    if moment is None or moment.tzinfo is not None:
        return moment
    return moment.replace(tzinfo=UTC)


def selected_episodes(
    session: Session,
    game: str,
    source: Sequence[str],
    status: Sequence[str],
    participant: Sequence[int],
    episode: Sequence[str],
    since: datetime | None,
    until: datetime | None,
    **more: Any,
) -> list[Episode]:
    """The episodes a demo selection's query parameters pick (`app.demos.select_episodes`;
    completed ones unless `status` says, times without a zone read as UTC, `more` the other
    filters), or 400 `bad_request` naming what is wrong with the selection."""
    try:
        return select_episodes(
            session,
            game,
            sources=source,
            statuses=status or ["completed"],
            started_after=utc(since),
            started_before=utc(until),
            participant_ids=participant,
            episode_ids=episode,
            **more,
        )
    except DemoError as error:
        raise ApiError(400, "bad_request", str(error)) from None


@router.get("/api/demos/export")
def export_demos(
    user: ExperimenterUser,
    session: SessionDep,
    game: str,
    format: Literal["npz", "minari"] = "npz",
    source: Annotated[list[str], Query()] = [],  # noqa: B006 (FastAPI reads, never mutates)
    status: Annotated[list[str], Query()] = [],  # noqa: B006
    participant: Annotated[list[RowId], Query()] = [],  # noqa: B006
    episode: Annotated[list[str], Query()] = [],  # noqa: B006
    since: datetime | None = None,
    until: datetime | None = None,
) -> FileResponse:
    episodes = selected_episodes(session, game, source, status, participant, episode, since, until)
    demos = load_demos(session, episodes)
    if not demos:
        raise ApiError(404, "no_demos", "no recorded episode matches the selection")
    workdir = Path(tempfile.mkdtemp(prefix="humanlike-demos-"))
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    if format == "npz":
        path = export_npz(demos, workdir / f"{game}-demos-{stamp}.npz")
        media_type = "application/octet-stream"
    else:
        export_minari(demos, workdir / "datasets")
        path = Path(
            shutil.make_archive(
                str(workdir / f"{game}-minari-{stamp}"), "zip", workdir / "datasets"
            )
        )
        media_type = "application/zip"
    session.add(
        AuditLog(
            user_id=user.id,
            action="demos.export",
            target=game,
            detail={"format": format, "episodes": [demo.id for demo in demos]},
        )
    )
    session.commit()
    return FileResponse(
        path,
        media_type=media_type,
        filename=path.name,
        background=BackgroundTask(shutil.rmtree, workdir, ignore_errors=True),
    )
