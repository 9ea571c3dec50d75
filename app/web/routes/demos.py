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
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse
from pydantic import BaseModel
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


class DemoSelectionQuery(BaseModel):
    """A demo selection as query parameters, for every route that selects demo episodes:
    repeatable `source`, `status`, `participant` (`RowId`s) and `episode`, `since` / `until` as
    ISO times."""

    game: str
    source: list[str] = []
    status: list[str] = []
    participant: list[RowId] = []
    episode: list[str] = []
    since: datetime | None = None
    until: datetime | None = None


def selected_episodes(
    session: Session, selection: DemoSelectionQuery, **more: Any
) -> list[Episode]:
    """The episodes `selection` picks (`app.demos.select_episodes`; completed ones unless its
    `status` says, times without a zone read as UTC, `more` the other filters), or 400
    `bad_request` naming what is wrong with the selection."""
    try:
        return select_episodes(
            session,
            selection.game,
            sources=selection.source,
            statuses=selection.status or ["completed"],
            started_after=utc(selection.since),
            started_before=utc(selection.until),
            participant_ids=selection.participant,
            episode_ids=selection.episode,
            **more,
        )
    except DemoError as error:
        raise ApiError(400, "bad_request", str(error)) from None


@router.get("/api/demos/export")
def export_demos(
    user: ExperimenterUser,
    session: SessionDep,
    selection: Annotated[DemoSelectionQuery, Query()],
    format: Literal["npz", "minari"] = "npz",
) -> FileResponse:
    game = selection.game
    episodes = selected_episodes(session, selection)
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
