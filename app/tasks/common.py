"""What the job kinds share: checks of policy references, the frozen demonstrations, a training
run's end (the policy registered, the checkpoint removed), JSON-safe results.

Each kind's `run` stays a few lines of library calls on top of these."""

from __future__ import annotations

import datetime as dt
import functools
import hashlib
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import AfterValidator
from sqlalchemy.orm import Session

from app.demos import load_demonstrations
from app.jobs.kinds import JobContext, JobParamsError, JobStopped
from app.models import Episode
from app.models import Policy as PolicyRow
from app.policies import load_stored_policy, register_policy
from games import GAMES

if TYPE_CHECKING:
    from agents.demonstrations import Demonstrations
    from agents.policy import Policy
    from agents.training import Checkpoint, TrainResult


def refuse(field: str, message: str) -> JobParamsError:
    return JobParamsError(f"{field}: {message}", [(field, message)])


def check_game(game: str) -> str:
    if game not in GAMES:
        raise ValueError(f"unknown game {game!r}; known: {', '.join(sorted(GAMES))}")
    return game


GameName = Annotated[str, AfterValidator(check_game)]
"""A `games.GAMES` name."""


def check_bot(game: str, bot: str | None, field: str = "bot") -> None:
    if bot is not None and bot not in GAMES[game].bots:
        known = ", ".join(repr(name) for name in sorted(GAMES[game].bots))
        raise refuse(field, f"game {game!r} has no bot {bot!r}; it has {known}")


def check_policy(
    session: Session, policy_id: int | None, game: str, field: str
) -> PolicyRow | None:
    """The policy row (None for no id), which exists and plays `game` (else a
    `JobParamsError` naming `field`)."""
    if policy_id is None:
        return None
    row = session.get(PolicyRow, policy_id)
    if row is None:
        raise refuse(field, f"no policy with id {policy_id}")
    if row.game != game:
        raise refuse(field, f"policy {policy_id} plays {row.game!r}, not {game!r}")
    return row


TEACHER_ALGORITHMS = {"apple": "dqn", "gopher": "dqn", "racer": "ddpg"}
"""The algorithm of each game's RL teacher, the only policies a hybrid student learns from."""


@functools.cache
def demo_observation_space(game: str) -> dict[str, Any]:
    """The observation space of `game`'s demonstrations (its play env's), as a policy file
    describes it (`agents.policy.space_to_dict`)."""
    from agents.policy import space_to_dict

    env = GAMES[game].make_play_env()
    try:
        return space_to_dict(env.observation_space)
    finally:
        env.close()


def _observations(space: Mapping[str, Any]) -> str:
    shape = space.get("shape")
    if space.get("type") == "Box" and isinstance(shape, list):
        return f"{tuple(shape)} {space.get('dtype')}"
    return str(space)


def check_teacher(session: Session, policy_id: int | None, game: str, field: str) -> None:
    """The policy is an RL teacher of `game` (`TEACHER_ALGORITHMS`) seeing the observations
    of the game's demonstrations, else a `JobParamsError` naming `field`: a student distilled
    from another student, or from a teacher of other observations, would learn from labels
    that are no teacher's (or fail at its first frame)."""
    row = check_policy(session, policy_id, game, field)
    if row is None:
        return
    expected = TEACHER_ALGORITHMS[game]
    if row.algorithm != expected:
        raise refuse(
            field,
            f"policy {policy_id} is a {row.algorithm!r} policy, not a teacher: the {game} "
            f"teacher is a {expected!r} policy",
        )
    seen = (row.params or {}).get("observation_space")
    wanted = demo_observation_space(game)
    if seen is not None and seen != wanted:
        raise refuse(
            field,
            f"policy {policy_id} sees observations {_observations(seen)}, the {game} "
            f"demonstrations hold {_observations(wanted)}",
        )


def load_policy_of(context: JobContext, policy_id: int) -> Policy:
    with context.session_factory() as session:
        return load_stored_policy(session, context.settings, policy_id)


def load_episodes(context: JobContext, game: str, ids: list[str]) -> Demonstrations:
    """The recorded episodes `ids` (whatever their status now), in this order, each with the rate
    it was recorded at (`app.demos.load_demo`'s `fps`); a ValueError when one was deleted since
    the job was submitted or they are not of `game`."""
    with context.session_factory() as session:
        rows = {row.id: row for row in session.query(Episode).filter(Episode.id.in_(ids))}
        missing = [episode_id for episode_id in ids if episode_id not in rows]
        if missing:
            raise ValueError(f"episodes deleted since the job was submitted: {missing[:5]}")
        demos = load_demonstrations(session, [rows[episode_id] for episode_id in ids])
    if demos.game != game:
        raise ValueError(f"the episodes are of {demos.game!r}, the job is for {game!r}")
    return demos


def job_demonstrations(context: JobContext, game: str) -> Demonstrations:
    """The job's frozen demo episodes, in their frozen order (`load_episodes`)."""
    return load_episodes(context, game, [str(episode) for episode in context.demo_episode_ids])


def checkpoint_of(context: JobContext) -> Checkpoint:
    """The job's checkpoint: signed with a key of the service's secret (`HUMANLIKE_SECRET_KEY`,
    so every worker sharing it resumes another's, and nothing else is unpickled), its resume
    written in the job's log."""
    from agents.training import Checkpoint

    def resumed(path: Path) -> None:
        saved = dt.datetime.fromtimestamp(path.stat().st_mtime, dt.UTC)
        context.log(f"resumed from its checkpoint {path.name}, saved {saved:%Y-%m-%dT%H:%M:%SZ}")

    key = hashlib.sha256(
        b"humanlike checkpoint\0" + context.settings.resolved_secret_key().encode()
    )
    store = context.artifacts
    name = context.checkpoint_name
    return Checkpoint(
        store.working_copy(name),
        every_s=context.settings.checkpoint_every_s,
        key=key.digest(),
        on_resume=resumed,
        on_save=lambda path: store.save_working_copy(name, path),
    )


def drop_checkpoint(context: JobContext) -> None:
    """Delete the job's checkpoint from the store (and its working copy on this host)."""
    context.artifacts.delete(context.checkpoint_name)


def device_of(context: JobContext, device: str | None) -> str:
    return device or context.settings.device


def jsonable(value: Any) -> Any:
    """`value` as plain JSON: NumPy and torch scalars unwrapped, NaN and infinities as null,
    tuples as lists, anything else as its string."""
    if isinstance(value, Mapping):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(item) for item in value]
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "item") and getattr(value, "ndim", 0) == 0:
        return jsonable(value.item())
    if hasattr(value, "tolist"):
        return jsonable(value.tolist())
    if isinstance(value, Path):
        return str(value)
    return str(value)


SUMMARY_METRICS = (
    "env_steps",
    "wall_s",
    "steps_per_second",
    "best_evaluation",
    "best_test_accuracy",
    "epochs",
)


def finish_training(
    context: JobContext,
    result: TrainResult,
    *,
    name: str | None,
    default_name: str,
    teacher_id: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A training's end: raise `JobStopped` if it was stopped (its checkpoint kept for the
    next attempt), else register the policy, drop the checkpoint, and answer the result
    `{"policy": id, "name": ..., <summary metrics>}`."""
    if result.stopped:
        context.log("stopped; the checkpoint is kept for the next attempt")
        raise JobStopped
    metrics = jsonable(result.metrics)
    summary = {key: metrics[key] for key in SUMMARY_METRICS if key in metrics}
    policy_name = name or default_name
    with context.session_factory() as session:
        row = register_policy(
            session,
            context.settings,
            result.policy,
            name=policy_name,
            job_id=context.job_id,
            teacher_id=teacher_id,
            metrics={**summary, **jsonable(dict(extra or {}))},
        )
        session.commit()
        policy_id = row.id
    drop_checkpoint(context)
    context.log(f"policy {policy_id} ({policy_name}) registered")
    return {"policy": policy_id, "name": policy_name, **summary, **jsonable(dict(extra or {}))}
