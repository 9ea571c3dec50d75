"""The `render_clips` job kind: a study's clips (or clips of an explicit list of episodes) rendered
into the artifact store (`artifacts/clips/{token}.mp4`) with a `clips` row each.

With `study` (an id or its slug), every source of the study gets `clips_per_source` clips cut
from its recorded episodes (`study_sources.episode_ids`; bot and policy sources are recorded
first by `record_demos`), at the study's `clip_seconds`. A source's episodes are shuffled by a
generator on (seed, source id) and its clip i comes from the i-th of those long enough for the
window (cycling when there are fewer such episodes than clips, each clip with its own window),
its window drawn by (seed, source id, i). A source none of whose episodes is as long as the
window fails the job, naming the source: it needs another, longer episode. A rerun keeps the
clips already made and renders only the missing ones.

With `episode_ids`, each episode (all of one game) gets one clip, its window drawn by (seed,
position in the list); an episode shorter than the window is refused when the job is submitted.
These clips belong to no study.

Rendering is `app.study.clips.render_clip`; the token (the file's name) is
`secrets.token_urlsafe`, derived from nothing. Progress is reported per clip.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field, field_validator, model_validator
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.jobs.kinds import FieldError, JobContext, JobKind, JobParams, JobStopped, Seed
from app.models import Clip, Episode, Study, StudySource
from app.tasks.common import refuse
from games import GAMES


class RenderClipsParams(JobParams):
    study: int | str | None = None
    """A study's id or slug: its sources' clips."""
    episode_ids: list[str] = Field(default_factory=list)
    """Or an explicit list of recorded episodes (one game), one clip each."""
    clip_seconds: float | None = Field(default=None, gt=0, le=600)
    """Default: the study's; with `episode_ids`, the paper's (15 s Apple and Gopher, 30 s racer)."""
    seed: Seed | None = None
    """Of the episode order and windows; default: the study's seed, else 0."""
    width: int | None = Field(default=None, ge=16, le=4096)
    """Even; default: the game's (`app.study.clips.DEFAULT_SIZES`)."""
    height: int | None = Field(default=None, ge=16, le=4096)
    fps: int | None = Field(default=None, ge=1, le=240)
    """Default: the game's tick rate."""
    hud: bool = False
    """Draw the score and time left over every clip."""

    @field_validator("width", "height")
    @classmethod
    def _even(cls, value: int | None) -> int | None:
        if value is not None and value % 2:
            raise ValueError("must be even (yuv420p halves both sides)")
        return value

    @model_validator(mode="after")
    def _one_target(self) -> RenderClipsParams:
        if (self.study is None) == (not self.episode_ids):
            raise FieldError("study", "give exactly one of study and episode_ids")
        return self


def find_study(session: Session, reference: int | str) -> Study | None:
    if isinstance(reference, int):
        return session.get(Study, reference)
    return session.scalar(select(Study).where(Study.name == reference))


def _usable_steps(episode: Episode) -> int:
    """The steps a replay has (`app.demos.load_demo` drops the last of an episode that has no
    final observation)."""
    return max(0, episode.steps - (1 if episode.final_observation is None else 0))


def _format(game: str, params: RenderClipsParams, clip_seconds: float | None) -> Any:
    from app.study.clips import default_format

    return default_format(
        game,
        clip_seconds=clip_seconds,
        width=params.width,
        height=params.height,
        fps=params.fps,
        hud=params.hud,
    )


def check_render(session: Session, params: RenderClipsParams) -> None:
    from app.study.clips import ClipError

    if params.study is not None:
        study = find_study(session, params.study)
        if study is None:
            raise refuse("study", f"no study {params.study!r}")
        if params.clip_seconds is not None and params.clip_seconds != study.clip_seconds:
            raise refuse(
                "clip_seconds",
                f"study {study.name!r} has clips of {study.clip_seconds} s; omit clip_seconds",
            )
        try:
            _format(study.game, params, study.clip_seconds)
        except ClipError as error:
            raise refuse("width", str(error)) from None
        return
    rows = {
        row.id: row
        for row in session.scalars(select(Episode).where(Episode.id.in_(params.episode_ids)))
    }
    missing = [episode_id for episode_id in params.episode_ids if episode_id not in rows]
    if missing:
        raise refuse("episode_ids", f"no recorded episode {missing[0]!r}")
    games = sorted({row.game for row in rows.values()})
    if len(games) > 1:
        raise refuse("episode_ids", f"the episodes are of several games ({', '.join(games)})")
    try:
        clip = _format(games[0], params, params.clip_seconds)
    except ClipError as error:
        raise refuse("clip_seconds", str(error)) from None
    window = clip.window_steps(GAMES[games[0]])
    for episode_id in params.episode_ids:
        row = rows[episode_id]
        if row.seed is None:
            raise refuse("episode_ids", f"episode {episode_id} has no seed: it cannot be replayed")
        if _usable_steps(row) < window:
            raise refuse(
                "episode_ids",
                f"episode {episode_id} has {_usable_steps(row)} steps, fewer than the "
                f"{clip.clip_seconds} s window's {window}",
            )


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([part % 2**63 for part in parts]).generate_state(1)[0])


def _write_clip(
    context: JobContext,
    session: Session,
    episode_id: str,
    clip: Any,
    window_seed: int,
    study_id: int | None,
    source_id: int | None,
) -> Clip:
    from app.study.clips import load_episode, new_clip_name, render_clip

    episode = load_episode(session, episode_id)
    token, name = new_clip_name()
    store = context.artifacts
    with tempfile.TemporaryDirectory(dir=store.scratch_dir(), prefix=".clip-") as scratch:
        rendered = render_clip(
            episode,
            Path(scratch) / f"{token}.mp4",
            clip_seconds=clip.clip_seconds,
            width=clip.width,
            height=clip.height,
            fps=clip.fps,
            hud=clip.hud,
            seed=window_seed,
        )
        stored = store.put(name, rendered.path)
    row = Clip(
        token=token,
        study_id=study_id,
        source_id=source_id,
        episode_id=episode_id,
        start_step=rendered.window_start,
        frames=rendered.frames,
        path=name,
        width=clip.width,
        height=clip.height,
        fps=clip.fps,
        hud=clip.hud,
        sha256=stored.sha256,
        job_id=context.job_id,
    )
    session.add(row)
    session.commit()
    return row


def _source_plan(session: Session, source: StudySource, window: int, seed: int) -> list[str]:
    """The source's episodes long enough for the window, in its seeded order."""
    ids = [str(episode_id) for episode_id in source.episode_ids or []]
    rows = {row.id: row for row in session.scalars(select(Episode).where(Episode.id.in_(ids)))}
    eligible = [
        i
        for i in ids
        if i in rows and rows[i].seed is not None and _usable_steps(rows[i]) >= window
    ]
    order = np.random.default_rng(_seed(seed, source.id)).permutation(len(eligible))
    return [eligible[int(i)] for i in order]


def run_render_clips(context: JobContext, params: RenderClipsParams) -> dict[str, Any]:
    started = time.perf_counter()
    made: list[int] = []
    with context.session_factory() as session:
        if params.study is not None:
            study = find_study(session, params.study)
            if study is None:
                raise refuse("study", f"no study {params.study!r}")
            clip = _format(study.game, params, study.clip_seconds)
            seed = params.seed if params.seed is not None else int(study.seed)
            window = clip.window_steps(GAMES[study.game])
            plans: list[tuple[StudySource, list[str], int]] = []
            for source in study.sources:
                plan = _source_plan(session, source, window, seed)
                if not plan:
                    raise refuse(
                        "study",
                        f"source {source.name!r} has no recorded episode of at least {window} "
                        f"steps ({clip.clip_seconds} s of {study.game}): it needs another, "
                        "longer episode",
                    )
                have = (
                    session.scalar(
                        select(func.count()).where(
                            Clip.study_id == study.id, Clip.source_id == source.id
                        )
                    )
                    or 0
                )
                plans.append((source, plan, int(have)))
            total = sum(max(0, study.clips_per_source - have) for _, _, have in plans)
            done = 0
            context.progress.update(phase="rendering", done=0, total=total, unit="clips")
            for source, plan, have in plans:
                for index in range(have, study.clips_per_source):
                    if context.should_stop():
                        raise JobStopped
                    row = _write_clip(
                        context,
                        session,
                        plan[index % len(plan)],
                        clip,
                        _seed(seed, source.id, index),
                        study.id,
                        source.id,
                    )
                    made.append(row.id)
                    done += 1
                    context.progress.update(phase="rendering", done=done, total=total, unit="clips")
            study_id: int | None = study.id
            game = study.game
        else:
            first = session.get(Episode, params.episode_ids[0])
            if first is None:
                raise refuse("episode_ids", f"no recorded episode {params.episode_ids[0]!r}")
            game = first.game
            clip = _format(game, params, params.clip_seconds)
            seed = params.seed if params.seed is not None else 0
            total = len(params.episode_ids)
            context.progress.update(phase="rendering", done=0, total=total, unit="clips")
            for index, episode_id in enumerate(params.episode_ids):
                if context.should_stop():
                    raise JobStopped
                row = _write_clip(
                    context, session, episode_id, clip, _seed(seed, index), None, None
                )
                made.append(row.id)
                context.progress.update(
                    phase="rendering", done=index + 1, total=total, unit="clips"
                )
            study_id = None
    wall_s = time.perf_counter() - started
    context.log(f"rendered {len(made)} clips in {wall_s:.1f} s")
    return {
        "clips": len(made),
        "clip_ids": made,
        "study": study_id,
        "game": game,
        "clip_seconds": clip.clip_seconds,
        "frames": clip.frames,
        "width": clip.width,
        "height": clip.height,
        "fps": clip.fps,
        "hud": clip.hud,
        "seed": seed,
        "wall_s": round(wall_s, 3),
    }


RENDER_CLIPS = JobKind(
    "render_clips",
    RenderClipsParams,
    run_render_clips,
    check=check_render,
    description="a study's clips (or clips of listed episodes) rendered as H.264 MP4",
)
