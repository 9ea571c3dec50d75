"""Demonstration datasets: select recorded episodes and export them to Minari or `.npz`.

`select_episodes` picks episodes by game, source (human, bot, policy), status, start dates,
participants or ids. `load_demos` reads their steps back into `Demo`s following the Minari
dataset standard: an episode of N steps has N+1 observations, terminations and truncations are
kept apart, and the seed stays with the episode.

An episode that ended early without its final observation (its server died: `interrupted`)
keeps N-1 of its N stored steps, the N-th step's observation becoming the final one; an episode
whose last stored step is neither terminated nor truncated (interrupted, abandoned, stopped) gets
that step marked truncated, since it was cut short from outside.

Exports:

- `export_minari(demos, out_dir)` builds a Minari dataset `humanlike/{game}-{source}-v0` under
  `out_dir` (Minari's `MINARI_DATASETS_PATH`) from in-memory episode buffers; episode metadata
  carry the seed and the HumanLike episode id, source, status and participant.
- `export_npz(demos, path)` writes one compressed `.npz`; its arrays are listed in `NPZ_ARRAYS`.
"""

from __future__ import annotations

import os
import threading
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Episode, EpisodeSource, EpisodeStatus, Step
from games import GAMES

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


@dataclass(frozen=True)
class Demo:
    episode_id: str
    game: str
    source: str
    status: str
    seed: int | None
    participant_id: int | None
    score: float | None
    observations: np.ndarray
    """N+1 observations."""
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    input_ids: np.ndarray
    seen_seqs: np.ndarray
    wall_times: np.ndarray

    def __len__(self) -> int:
        return len(self.rewards)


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
) -> list[Episode]:
    """Episodes of `game` matching every filter given, oldest first; empty filters match all."""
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
    return list(session.scalars(query.order_by(Episode.started_at, Episode.id)))


def _enum(enum_class: type[EpisodeSource] | type[EpisodeStatus], value: str) -> Any:
    try:
        return enum_class(value)
    except ValueError:
        known = [member.value for member in enum_class]
        raise DemoError(f"unknown {enum_class.__name__} {value!r}; known: {known}") from None


def load_demo(session: Session, episode: Episode) -> Demo | None:
    """The episode's steps as arrays (None when fewer than one step survives)."""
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
    return Demo(
        episode_id=episode.id,
        game=episode.game,
        source=episode.source.value,
        status=episode.status.value,
        seed=episode.seed,
        participant_id=episode.participant_id,
        score=episode.score,
        observations=observations,
        actions=np.asarray([row.action for row in rows]),
        rewards=np.array([row.reward for row in rows], dtype=np.float64),
        terminations=terminations,
        truncations=truncations,
        input_ids=np.array([row.input_id or 0 for row in rows], dtype=np.int64),
        seen_seqs=np.array([row.seen_seq or 0 for row in rows], dtype=np.int64),
        wall_times=np.array([row.wall_time for row in rows], dtype=np.float64),
    )


def load_demos(session: Session, episodes: Sequence[Episode]) -> list[Demo]:
    demos = [load_demo(session, episode) for episode in episodes]
    return [demo for demo in demos if demo is not None]


def _spaces(game: str) -> tuple[gym.Space, gym.Space]:
    env = GAMES[game].make_play_env()
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _single_game(demos: Sequence[Demo]) -> str:
    if not demos:
        raise DemoError("no episode matches the selection")
    games = {demo.game for demo in demos}
    if len(games) != 1:
        raise DemoError(f"an export holds one game; the selection has {sorted(games)}")
    return games.pop()


def export_npz(demos: Sequence[Demo], path: Path) -> Path:
    """Write `demos` to one compressed `.npz` (see `NPZ_ARRAYS`); returns the path."""
    _single_game(demos)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    _, action_space = _spaces(demos[0].game)
    np.savez_compressed(
        path,
        observations=np.concatenate([demo.observations for demo in demos]),
        actions=np.concatenate([demo.actions for demo in demos]).astype(action_space.dtype),
        rewards=np.concatenate([demo.rewards for demo in demos]),
        terminations=np.concatenate([demo.terminations for demo in demos]),
        truncations=np.concatenate([demo.truncations for demo in demos]),
        input_ids=np.concatenate([demo.input_ids for demo in demos]),
        seen_seqs=np.concatenate([demo.seen_seqs for demo in demos]),
        wall_times=np.concatenate([demo.wall_times for demo in demos]),
        episode_lengths=np.array([len(demo) for demo in demos], dtype=np.int64),
        episode_ids=np.array([demo.episode_id for demo in demos]),
        seeds=np.array([-1 if demo.seed is None else demo.seed for demo in demos], dtype=np.int64),
        sources=np.array([demo.source for demo in demos]),
        statuses=np.array([demo.status for demo in demos]),
        scores=np.array(
            [np.nan if demo.score is None else demo.score for demo in demos], dtype=np.float64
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


def export_minari(demos: Sequence[Demo], out_dir: Path) -> str:
    """Build a Minari dataset of `demos` under `out_dir`; returns its dataset id.

    Load it with `MINARI_DATASETS_PATH=out_dir` and `minari.load_dataset(dataset_id)`.
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    game = _single_game(demos)
    spec = GAMES[game]
    sources = sorted({demo.source for demo in demos})
    dataset_id = minari_dataset_id(game, sources)
    observation_space, action_space = _spaces(game)
    buffers = [
        EpisodeBuffer(
            id=index,
            seed=demo.seed,
            observations=demo.observations.astype(observation_space.dtype),
            actions=demo.actions.astype(action_space.dtype),
            rewards=demo.rewards.tolist(),
            terminations=demo.terminations.tolist(),
            truncations=demo.truncations.tolist(),
        )
        for index, demo in enumerate(demos)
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
            description=f"{len(demos)} recorded {game} episodes, sources: {', '.join(sources)}",
        )
        dataset.storage.update_episode_metadata(
            [
                {
                    "humanlike_episode_id": demo.episode_id,
                    "source": demo.source,
                    "status": demo.status,
                    "participant_id": -1 if demo.participant_id is None else demo.participant_id,
                }
                for demo in demos
            ],
            episode_indices=range(len(demos)),
        )
    return dataset_id
