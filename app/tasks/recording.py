"""The data job kinds: `record_demos` (a bot or a policy playing, recorded into the episodes
table) and `export_demos` (a selection as Minari or `.npz` in the artifact store).

`record_demos` plays through the very session code people play through
(`app.play.session.PlaySession`: the game's key map, the step loop, the recorder) on a clock that
does not wait for wall time; `humanlike bot record` is a shortcut for it. Bot episodes are
stored with source `bot` and the bot's name, policy episodes with source `policy` and the
policy's id, so neither is ever taken for human data. Episode i is seeded `seed + i`.

Every episode a `record_demos` job records carries the job's id in its flags (`{"job": id}`), so
an attempt of a job that was stopped or whose worker died resumes: it finds the episodes the job
already recorded to their end and records only the others, with the seeds they would have had.
"""

from __future__ import annotations

import asyncio
import dataclasses
import statistics
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import Field, model_validator
from sqlalchemy.orm import Session

from app.artifacts import DirectoryStore
from app.demos import DemoSelection, export_minari, export_npz
from app.jobs.kinds import (
    FieldError,
    JobContext,
    JobKind,
    JobParams,
    JobStopped,
    Seed,
)
from app.models import Episode, EpisodeSource, EpisodeStatus
from app.play.actors import BotActor, PolicyActor
from app.play.episode import EpisodeEnd, EpisodeSink, EpisodeStart, StepRecord
from app.play.recorder import Recorder
from app.play.session import FastClock, PlaySession
from app.policies import get_policy_row, load_stored_policy
from app.tasks.common import GameName, check_bot, check_policy, job_demonstrations
from games import GAMES

JOB_FLAG = "job"
"""The key of an episode's flags naming the `record_demos` job that recorded it."""


class RecordDemosParams(JobParams):
    game: GameName = "apple"
    bot: str | None = None
    """A scripted player of the game (e.g. humanlike)."""
    policy: int | None = None
    """A trained policy's id."""
    episodes: int = Field(default=20, gt=0, le=100_000)
    seed: Seed = 0
    """Episode i is seeded seed + i."""

    @model_validator(mode="after")
    def _one_player(self) -> RecordDemosParams:
        if (self.bot is None) == (self.policy is None):
            raise FieldError("bot", "give exactly one of bot and policy")
        return self


def check_record(session: Session, params: RecordDemosParams) -> None:
    check_bot(params.game, params.bot)
    check_policy(session, params.policy, params.game, "policy")


def actor_factory(
    context: JobContext, params: RecordDemosParams
) -> tuple[Callable[[int], Any], str]:
    """How to make each episode's actor, and the player's name."""
    spec = GAMES[params.game]
    if params.bot is not None:
        bot = params.bot
        return (lambda seed: BotActor(spec, bot, seed=seed)), bot

    assert params.policy is not None
    with context.session_factory() as session:
        name = get_policy_row(session, params.policy).name
        policy = load_stored_policy(session, context.settings, params.policy)
    actor = PolicyActor(policy, name, policy_id=params.policy)
    return (lambda seed: actor), name


class JobTaggingSink:
    """The recorder, with `{"job": job_id}` added to every episode's flags when it ends."""

    def __init__(self, sink: EpisodeSink, job_id: int) -> None:
        self.sink = sink
        self.job_id = job_id

    def start_episode(self, start: EpisodeStart) -> None:
        self.sink.start_episode(start)

    def append_step(self, episode_id: str, step: StepRecord) -> None:
        self.sink.append_step(episode_id, step)

    def add_event(self, episode_id: str, kind: str, step: int, detail: dict[str, Any]) -> None:
        self.sink.add_event(episode_id, kind, step, detail)

    def finish_episode(self, end: EpisodeEnd) -> None:
        flags = {**end.flags, JOB_FLAG: self.job_id}
        self.sink.finish_episode(dataclasses.replace(end, flags=flags))


@dataclass(frozen=True)
class RecordedEpisode:
    episode_id: str
    seed: int
    score: float


def recorded_by_job(context: JobContext, params: RecordDemosParams) -> dict[int, RecordedEpisode]:
    """The episodes this job recorded to their end on an earlier attempt, by seed."""
    seeds = (params.seed, params.seed + params.episodes)
    source = EpisodeSource.BOT if params.bot is not None else EpisodeSource.POLICY
    with context.session_factory() as session:
        rows = (
            session.query(Episode)
            .filter(
                Episode.game == params.game,
                Episode.source == source,
                Episode.status == EpisodeStatus.COMPLETED,
                Episode.seed >= seeds[0],
                Episode.seed < seeds[1],
            )
            .order_by(Episode.started_at, Episode.id)
            .all()
        )
        found: dict[int, RecordedEpisode] = {}
        for row in rows:
            if (row.flags or {}).get(JOB_FLAG) == context.job_id and row.seed is not None:
                found.setdefault(row.seed, RecordedEpisode(row.id, row.seed, float(row.score or 0)))
    return found


def run_record_demos(context: JobContext, params: RecordDemosParams) -> dict[str, Any]:
    recorded = recorded_by_job(context, params)
    if recorded:
        context.log(f"resuming: {len(recorded)} episodes were recorded by an earlier attempt")
    make_actor, player = actor_factory(context, params)
    recorder = Recorder(context.session_factory, server_instance=f"job-{uuid.uuid4().hex}")
    sink = JobTaggingSink(recorder, context.job_id)
    recorder.start()

    async def play_all() -> None:
        for index in range(params.episodes):
            seed = params.seed + index
            if seed in recorded:
                continue
            if context.should_stop():
                context.log(f"stopped after {len(recorded)} episodes (they stay recorded)")
                raise JobStopped
            session = PlaySession(
                GAMES[params.game], make_actor(seed), sink, seed=seed, clock=FastClock()
            )
            session.start()
            await session.done.wait()
            recorded[seed] = RecordedEpisode(session.episode_id, seed, float(session.score))
            context.progress.update(
                phase="recording", done=len(recorded), total=params.episodes, unit="episodes"
            )

    try:
        asyncio.run(play_all())
    finally:
        recorder.stop()
    episodes = [recorded[seed] for seed in sorted(recorded)]
    scores = [episode.score for episode in episodes]
    return {
        "game": params.game,
        "source": "bot" if params.bot is not None else "policy",
        "bot": params.bot,
        "policy": params.policy,
        "player": player,
        "episodes": len(episodes),
        "episode_ids": [episode.episode_id for episode in episodes],
        "seeds": [episode.seed for episode in episodes],
        "scores": scores,
        "average": statistics.fmean(scores),
        "std": statistics.pstdev(scores) if len(scores) > 1 else 0.0,
    }


class ExportDemosParams(JobParams):
    game: GameName = "apple"
    demos: DemoSelection = Field(default_factory=DemoSelection)
    format: Literal["npz", "minari"] = "npz"


def run_export_demos(context: JobContext, params: ExportDemosParams) -> dict[str, Any]:
    demos = job_demonstrations(context, params.game)
    prefix = f"exports/job-{context.job_id}"
    result: dict[str, Any] = {
        "format": params.format,
        "episodes": len(demos),
        "steps": demos.num_steps,
    }
    store = context.artifacts
    with store.staging(prefix) as out_dir:
        if params.format == "npz":
            path = export_npz(list(demos), out_dir / f"{params.game}-demos.npz")
        else:
            result["dataset_id"] = export_minari(list(demos), out_dir / "minari")
            path = out_dir / "minari"
        result["path"] = f"{prefix}/{path.relative_to(out_dir).as_posix()}"
    # A local copy for whoever runs the job here: a Minari dataset is a folder, which only the
    # directory store keeps as one.
    if params.format == "npz":
        result["file"] = str(store.local_path(result["path"]).resolve())
    elif isinstance(store, DirectoryStore):
        result["file"] = str((store.root / result["path"]).resolve())
    context.log(f"exported {len(demos)} episodes to {result['path']}")
    return result


RECORD_DEMOS = JobKind(
    "record_demos",
    RecordDemosParams,
    run_record_demos,
    uses_torch=True,
    check=check_record,
    description="a bot or a policy playing, recorded into the episodes table",
)
EXPORT_DEMOS = JobKind(
    "export_demos",
    ExportDemosParams,
    run_export_demos,
    description="a demo selection as Minari or .npz in the artifact store",
)
