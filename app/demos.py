"""Demonstration datasets: select recorded episodes and export them to Minari or `.npz`.

`select_episodes` picks episodes by game, source (human, bot, policy), status, start dates,
participants, the bot or policy that played, ids, leaving practice rounds out if asked.
`load_demos` reads their steps back into `agents.demonstrations.Episode`s,
the Minari-like type every learner reads: an episode of N steps has N+1 observations,
terminations and truncations are kept apart, and the seed and score stay with the episode; its
`metadata` holds the status and participant, its `extras` the client's input ids, the frame seqs
those inputs were made on and the steps' wall times. `load_demonstrations` gives a selection as
one `agents.demonstrations.Demonstrations`, the set a trainer takes.

A job's `demos.*` parameters are a `DemoSelection`; `resolve_demos(session, params)` gives the
ids of the episodes it matches (a `JobParamsError` naming `demos` when none does), which
`submit_job` freezes into the job. The module loads no torch (`agents.demonstrations` is
imported where episodes are built), so the web process and the job parameter models may use it.

An episode that ended early without its final observation (its server died: `interrupted`)
keeps N-1 of its N stored steps, the N-th step's observation becoming the final one; an episode
whose last stored step is neither terminated nor truncated (interrupted, abandoned, stopped) gets
that step marked truncated, since it was cut short from outside.

Exports:

- `export_minari(episodes, out_dir)` builds a Minari dataset `humanlike/{game}-{source}-v0` under
  `out_dir` (Minari's `MINARI_DATASETS_PATH`) from in-memory episode buffers; episode metadata
  carry the seed and the HumanLike episode id, source, status and participant.
- `export_npz(episodes, path)` writes one compressed `.npz`; its arrays are listed in `NPZ_ARRAYS`.
"""

from __future__ import annotations

import json
import os
import threading
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import gymnasium as gym
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.jobs.kinds import JobParams, JobParamsError
from app.models import Episode, EpisodeSource, EpisodeStatus, Step
from games import GAMES

if TYPE_CHECKING:
    from agents import demonstrations
    from agents.demonstrations import Demonstrations

NPZ_ARRAYS = {
    "observations": "all episodes' observations, N+1 per episode, concatenated",
    "actions": "all episodes' actions, N per episode, concatenated",
    "rewards": "float64, N per episode",
    "terminations": "bool, N per episode",
    "truncations": "bool, N per episode",
    "input_ids": "int64, N per episode: the client input id in effect (0: none)",
    "seen_seqs": "int64, N per episode: frame seq on screen when that input was made (0: none)",
    "wall_times": "float64, N per episode: seconds since the epoch",
    "episode_lengths": "int64, one per episode: N",
    "episode_ids": "str, one per episode",
    "seeds": "int64, one per episode (-1: unknown)",
    "sources": "str, one per episode: human, bot or policy",
    "statuses": "str, one per episode",
    "scores": "float64, one per episode (NaN: unknown)",
}


class DemoError(ValueError):
    """The export cannot be made as asked (no such game, nothing selected, bad output path)."""


def select_episodes(
    session: Session,
    game: str,
    *,
    sources: Sequence[str] = (),
    statuses: Sequence[str] = (EpisodeStatus.COMPLETED.value,),
    started_after: datetime | None = None,
    started_before: datetime | None = None,
    participant_ids: Sequence[int] = (),
    episode_ids: Sequence[str] = (),
    bot_name: str | None = None,
    policy_id: int | None = None,
    exclude_practice: bool = False,
) -> list[Episode]:
    """Episodes of `game` matching every filter given, oldest first; empty filters match all.

    `bot_name` and `policy_id` keep the episodes of one scripted bot or one trained policy;
    `exclude_practice` leaves out practice rounds (episodes whose `flags` hold
    `"practice": true`)."""
    if game not in GAMES:
        raise DemoError(f"unknown game {game!r}; known: {sorted(GAMES)}")
    query = select(Episode).where(Episode.game == game)
    if sources:
        query = query.where(Episode.source.in_([_enum(EpisodeSource, s) for s in sources]))
    if statuses:
        query = query.where(Episode.status.in_([_enum(EpisodeStatus, s) for s in statuses]))
    if started_after is not None:
        query = query.where(Episode.started_at >= started_after)
    if started_before is not None:
        query = query.where(Episode.started_at < started_before)
    if participant_ids:
        query = query.where(Episode.participant_id.in_(list(participant_ids)))
    if episode_ids:
        query = query.where(Episode.id.in_(list(episode_ids)))
    if bot_name is not None:
        query = query.where(Episode.bot_name == bot_name)
    if policy_id is not None:
        query = query.where(Episode.policy_id == policy_id)
    episodes = list(session.scalars(query.order_by(Episode.started_at, Episode.id)))
    if exclude_practice:
        episodes = [episode for episode in episodes if not (episode.flags or {}).get("practice")]
    return episodes


EpisodeSourceName = Literal["human", "bot", "policy"]
EpisodeStatusName = Literal["completed", "interrupted", "abandoned", "running"]


def _completed() -> list[EpisodeStatusName]:
    return ["completed"]


def _as_list(value: Any) -> Any:
    return [value] if isinstance(value, str | int) and not isinstance(value, bool) else value


class DemoSelection(BaseModel):
    """Which recorded episodes a job learns from or scores (`demos.*` parameters).

    Every filter given must match; the game defaults to the job's `game`. When the job is
    submitted the matching episode ids are frozen into `jobs.demo_episode_ids`; a selection that
    matches nothing is refused (naming `demos`)."""

    model_config = ConfigDict(extra="forbid")

    game: str | None = None
    source: list[EpisodeSourceName] = Field(default_factory=list)
    """human, bot or policy (one or a list; empty: any)."""
    status: list[EpisodeStatusName] = Field(default_factory=_completed)
    bot: str | None = None
    """Only episodes of this scripted bot."""
    policy: int | None = None
    """Only episodes played by this policy id."""
    participant: list[int] = Field(default_factory=list)
    since: datetime | None = None
    """Started at or after (ISO date or time; UTC unless it says otherwise)."""
    until: datetime | None = None
    """Started before."""
    episodes: list[str] = Field(default_factory=list)
    """Explicit episode ids."""
    exclude_practice: bool = True
    """Leave out practice episodes (those whose `flags` say `"practice": true`)."""

    _lists = field_validator("source", "status", "participant", "episodes", mode="before")(_as_list)

    @field_validator("since", "until")
    @classmethod
    def _utc(cls, value: datetime | None) -> datetime | None:
        if value is not None and value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value


def demo_selection(params: JobParams) -> DemoSelection | None:
    selection = getattr(params, "demos", None)
    return selection if isinstance(selection, DemoSelection) else None


def select_selected(
    session: Session, game: str, selection: DemoSelection, sources: Sequence[str] = ()
) -> list[Episode]:
    """`select_episodes` with the filters of a demo selection; `sources` stand in for the
    selection's when it names none."""
    return select_episodes(
        session,
        game,
        sources=selection.source or list(sources),
        statuses=selection.status,
        started_after=selection.since,
        started_before=selection.until,
        participant_ids=selection.participant,
        episode_ids=selection.episodes,
        bot_name=selection.bot,
        policy_id=selection.policy,
        exclude_practice=selection.exclude_practice,
    )


def resolve_demos(session: Session, params: JobParams) -> list[str]:
    """The ids of the recorded episodes the job's `demos` selection matches (oldest first)."""
    selection = demo_selection(params)
    if selection is None:
        return []
    game = getattr(params, "game", None)
    if selection.game is not None and game is not None and selection.game != game:
        message = f"the demonstrations' game {selection.game!r} is not the job's game {game!r}"
        raise JobParamsError(f"demos.game: {message}", [("demos.game", message)])
    game = selection.game or game
    if game is None:
        raise JobParamsError("demos.game: which game?", [("demos.game", "which game?")])
    try:
        episodes = select_selected(session, game, selection)
    except DemoError as error:
        raise JobParamsError(f"demos: {error}", [("demos", str(error))]) from None
    if not episodes:
        message = "no recorded episode matches the selection"
        filters = selection.model_dump(mode="json", exclude_defaults=True)
        raise JobParamsError(
            f"demos: {message} (game {game!r}, {json.dumps(filters)})", [("demos", message)]
        )
    return [episode.id for episode in episodes]


def _enum(enum_class: type[EpisodeSource] | type[EpisodeStatus], value: str) -> Any:
    try:
        return enum_class(value)
    except ValueError:
        known = [member.value for member in enum_class]
        raise DemoError(f"unknown {enum_class.__name__} {value!r}; known: {known}") from None


def load_demo(session: Session, episode: Episode) -> demonstrations.Episode | None:
    """The episode's steps (None when fewer than one step survives)."""
    from agents import demonstrations  # here: it loads torch, which the web process never needs

    rows = session.execute(
        select(
            Step.observation,
            Step.action,
            Step.reward,
            Step.terminated,
            Step.truncated,
            Step.input_id,
            Step.seen_seq,
            Step.wall_time,
            Step.info,
        )
        .where(Step.episode_id == episode.id)
        .order_by(Step.index)
    ).all()
    if episode.observation_dtype is None or episode.observation_shape is None:
        return None
    dtype = np.dtype(episode.observation_dtype)
    shape = tuple(episode.observation_shape)

    def decode(blob: bytes) -> np.ndarray:
        return np.frombuffer(blob, dtype=dtype).reshape(shape)

    final = episode.final_observation
    if final is None:
        if len(rows) < 2:
            return None
        final, rows = rows[-1].observation, rows[:-1]
    if not rows:
        return None
    observations = np.stack([decode(row.observation) for row in rows] + [decode(final)])
    terminations = np.array([row.terminated for row in rows], dtype=bool)
    truncations = np.array([row.truncated for row in rows], dtype=bool)
    if not (terminations[-1] or truncations[-1]):
        truncations[-1] = True
    spec = GAMES.get(episode.game)
    info_keys = spec.info_keys if spec is not None else ()
    infos = (
        tuple({key: row.info[key] for key in info_keys if key in row.info} for row in rows)
        if info_keys
        else ()
    )
    return demonstrations.Episode(
        id=episode.id,
        game=episode.game,
        source=episode.source.value,
        observations=observations,
        actions=np.asarray([row.action for row in rows]),
        rewards=np.array([row.reward for row in rows], dtype=np.float64),
        terminations=terminations,
        truncations=truncations,
        seed=episode.seed,
        score=episode.score,
        infos=infos,
        extras={
            "input_ids": np.array([row.input_id or 0 for row in rows], dtype=np.int64),
            "seen_seqs": np.array([row.seen_seq or 0 for row in rows], dtype=np.int64),
            "wall_times": np.array([row.wall_time for row in rows], dtype=np.float64),
        },
        # The rate it was played at, where the row knows it: the behaviour statistics are in
        # seconds, and a Gopher student learns (and acts) at the rate its demos were decided at.
        metadata={
            "status": episode.status.value,
            "participant_id": episode.participant_id,
            **({"fps": episode.fps} if episode.fps else {}),
        },
    )


def load_demos(session: Session, episodes: Sequence[Episode]) -> list[demonstrations.Episode]:
    """The episodes that have steps to learn from, in the order given."""
    loaded = [load_demo(session, episode) for episode in episodes]
    return [episode for episode in loaded if episode is not None]


def load_demonstrations(session: Session, episodes: Sequence[Episode]) -> Demonstrations:
    """A selection (`select_episodes`) as the demonstrations a trainer takes."""
    from agents.demonstrations import Demonstrations

    loaded = load_demos(session, episodes)
    _single_game(loaded)
    try:
        return Demonstrations(tuple(loaded))
    except ValueError as error:
        raise DemoError(str(error)) from None


def _spaces(game: str) -> tuple[gym.Space, gym.Space]:
    env = GAMES[game].make_play_env()
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _single_game(episodes: Sequence[demonstrations.Episode]) -> str:
    if not episodes:
        raise DemoError("no episode matches the selection")
    games = {episode.game for episode in episodes}
    if len(games) != 1:
        raise DemoError(f"an export holds one game; the selection has {sorted(games)}")
    return games.pop()


def _extra(episode: demonstrations.Episode, name: str) -> np.ndarray:
    """A recorded extra; episodes not played through the service (bot and policy rollouts made
    in-process) have none: 0 for ids and seqs, NaN for wall times."""
    if name in episode.extras:
        return np.asarray(episode.extras[name])
    if name == "wall_times":
        return np.full(len(episode), np.nan)
    return np.zeros(len(episode), dtype=np.int64)


def _status(episode: demonstrations.Episode) -> str:
    return str(episode.metadata.get("status", ""))


def _participant(episode: demonstrations.Episode) -> int:
    participant = episode.metadata.get("participant_id")
    return -1 if participant is None else int(participant)


def export_npz(episodes: Sequence[demonstrations.Episode], path: Path) -> Path:
    """Write `episodes` to one compressed `.npz` (see `NPZ_ARRAYS`); returns the path."""
    game = _single_game(episodes)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    _, action_space = _spaces(game)
    np.savez_compressed(
        path,
        observations=np.concatenate([episode.observations for episode in episodes]),
        actions=np.concatenate([episode.actions for episode in episodes]).astype(
            action_space.dtype
        ),
        rewards=np.concatenate([episode.rewards for episode in episodes]),
        terminations=np.concatenate([episode.terminations for episode in episodes]),
        truncations=np.concatenate([episode.truncations for episode in episodes]),
        input_ids=np.concatenate([_extra(episode, "input_ids") for episode in episodes]),
        seen_seqs=np.concatenate([_extra(episode, "seen_seqs") for episode in episodes]),
        wall_times=np.concatenate([_extra(episode, "wall_times") for episode in episodes]),
        episode_lengths=np.array([len(episode) for episode in episodes], dtype=np.int64),
        episode_ids=np.array([episode.id for episode in episodes]),
        seeds=np.array(
            [-1 if episode.seed is None else episode.seed for episode in episodes], dtype=np.int64
        ),
        sources=np.array([episode.source for episode in episodes]),
        statuses=np.array([_status(episode) for episode in episodes]),
        scores=np.array(
            [np.nan if episode.score is None else episode.score for episode in episodes],
            dtype=np.float64,
        ),
    )
    return path


_MINARI_PATH_LOCK = threading.Lock()


@contextmanager
def _minari_root(out_dir: Path) -> Iterator[None]:
    # Minari finds its datasets through one environment variable; hold it while writing.
    with _MINARI_PATH_LOCK:
        previous = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = str(out_dir.resolve())
        try:
            yield
        finally:
            if previous is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = previous


def minari_dataset_id(game: str, sources: Sequence[str]) -> str:
    label = "-".join(sorted(set(sources))) or "all"
    return f"humanlike/{game}-{label}-v0"


def export_minari(episodes: Sequence[demonstrations.Episode], out_dir: Path) -> str:
    """Build a Minari dataset of `episodes` under `out_dir`; returns its dataset id.

    Load it with `MINARI_DATASETS_PATH=out_dir` and `minari.load_dataset(dataset_id)`.
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    game = _single_game(episodes)
    spec = GAMES[game]
    sources = sorted({episode.source for episode in episodes})
    dataset_id = minari_dataset_id(game, sources)
    observation_space, action_space = _spaces(game)
    buffers = [
        EpisodeBuffer(
            id=index,
            seed=episode.seed,
            observations=episode.observations.astype(observation_space.dtype),
            actions=episode.actions.astype(action_space.dtype),
            rewards=episode.rewards.tolist(),
            terminations=episode.terminations.tolist(),
            truncations=episode.truncations.tolist(),
        )
        for index, episode in enumerate(episodes)
    ]
    out_dir.mkdir(parents=True, exist_ok=True)
    with _minari_root(out_dir), warnings.catch_warnings():
        if (out_dir / dataset_id).exists():
            raise DemoError(f"{out_dir / dataset_id} exists; choose another --out")
        # Minari warns about authorship fields a local recording has nothing to put in.
        warnings.filterwarnings("ignore", category=UserWarning, module="minari")
        dataset = minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            env=spec.env_id,
            algorithm_name="humanlike-recording",
            observation_space=observation_space,
            action_space=action_space,
            description=(
                f"{len(episodes)} recorded {game} episodes, sources: {', '.join(sources)}"
            ),
        )
        dataset.storage.update_episode_metadata(
            [
                {
                    "humanlike_episode_id": episode.id,
                    "source": episode.source,
                    "status": _status(episode),
                    "participant_id": _participant(episode),
                }
                for episode in episodes
            ],
            episode_indices=range(len(episodes)),
        )
    return dataset_id
