"""The data job kinds: `record_demos` (a bot or a policy playing, recorded into the episodes
table) and `export_demos` (a selection as Minari or `.npz` in the artifact store).

`record_demos` plays through the very session code people play through
(`app.play.session.PlaySession`: the game's key map, the step loop, the recorder) on a clock that
does not wait for wall time; `humanlike bot record` is a shortcut for it. Bot episodes are
stored with source `bot` and the bot's name, policy episodes with source `policy` and the
policy's id, so neither is ever taken for human data. Episode i is seeded `seed + i`.
"""

from __future__ import annotations

import asyncio
import statistics
import uuid
from collections.abc import Callable
from typing import Any, Literal

from pydantic import Field, model_validator
from sqlalchemy.orm import Session

from app.jobs.helpers import GameName, check_bot, check_policy, job_demonstrations
from app.jobs.kinds import (
    DemoSelection,
    FieldError,
    JobContext,
    JobKind,
    JobParams,
    JobStopped,
)
from games import GAMES


class RecordDemosParams(JobParams):
    game: GameName = "apple"
    bot: str | None = None
    """A scripted player of the game (e.g. humanlike)."""
    policy: int | None = None
    """A trained policy's id."""
    episodes: int = Field(default=20, gt=0, le=100_000)
    seed: int = 0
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
    from app.play.actors import BotActor, PolicyActor

    spec = GAMES[params.game]
    if params.bot is not None:
        bot = params.bot
        return (lambda seed: BotActor(spec, bot, seed=seed)), bot
    from app.jobs.policies import get_policy_row, load_stored_policy

    assert params.policy is not None
    with context.session_factory() as session:
        name = get_policy_row(session, params.policy).name
        policy = load_stored_policy(session, context.settings, params.policy)
    actor = PolicyActor(policy, name, policy_id=params.policy)
    return (lambda seed: actor), name


def run_record_demos(context: JobContext, params: RecordDemosParams) -> dict[str, Any]:
    from app.play.recorder import Recorder
    from app.play.session import FastClock, PlaySession

    make_actor, player = actor_factory(context, params)
    recorder = Recorder(context.session_factory, server_instance=f"job-{uuid.uuid4().hex}")
    recorder.start()
    recorded: list[PlaySession] = []

    async def play_all() -> None:
        for index in range(params.episodes):
            if context.should_stop():
                context.log(f"stopped after {index} episodes (they stay recorded)")
                raise JobStopped
            seed = params.seed + index
            session = PlaySession(
                GAMES[params.game], make_actor(seed), recorder, seed=seed, clock=FastClock()
            )
            session.start()
            await session.done.wait()
            recorded.append(session)
            context.progress.update(
                phase="recording", done=index + 1, total=params.episodes, unit="episodes"
            )

    try:
        asyncio.run(play_all())
    finally:
        recorder.stop()
    scores = [float(session.score) for session in recorded]
    return {
        "game": params.game,
        "source": "bot" if params.bot is not None else "policy",
        "bot": params.bot,
        "policy": params.policy,
        "player": player,
        "episodes": len(recorded),
        "episode_ids": [session.episode_id for session in recorded],
        "seeds": [session.seed for session in recorded],
        "scores": scores,
        "average": statistics.fmean(scores),
        "std": statistics.pstdev(scores) if len(scores) > 1 else 0.0,
    }


class ExportDemosParams(JobParams):
    game: GameName = "apple"
    demos: DemoSelection = Field(default_factory=DemoSelection)
    format: Literal["npz", "minari"] = "npz"


def run_export_demos(context: JobContext, params: ExportDemosParams) -> dict[str, Any]:
    from app.demos import export_minari, export_npz

    demos = job_demonstrations(context, params.game)
    out_dir = context.artifacts_dir / "exports" / f"job-{context.job_id}"
    result: dict[str, Any] = {
        "format": params.format,
        "episodes": len(demos),
        "steps": demos.num_steps,
    }
    if params.format == "npz":
        path = export_npz(list(demos), out_dir / f"{params.game}-demos.npz")
    else:
        result["dataset_id"] = export_minari(list(demos), out_dir / "minari")
        path = out_dir / "minari"
    result["path"] = str(path.relative_to(context.artifacts_dir))
    result["file"] = str(path.resolve())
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
