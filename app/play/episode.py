"""What a play session hands to its recorder, and the states a session goes through.

`EpisodeStart`, `StepRecord` and `EpisodeEnd` are the records of one episode; an `EpisodeSink`
(`app.play.recorder.Recorder` in the web service) receives them. They carry no reference to the
session that made them, so a sink depends on these types only. `EpisodeHistory` goes the other
way: what a session is rebuilt from when its episode resumes on another server process.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Protocol

from app.models import EpisodeStatus


class SessionState(enum.StrEnum):
    """Where a `PlaySession` stands: ticking, paused (not started yet, tab hidden, socket
    dropped), or over."""

    RUNNING = "running"
    PAUSED = "paused"
    ENDED = "ended"


@dataclass(frozen=True)
class EpisodeStart:
    episode_id: str
    game: str
    game_version: str
    seed: int
    source: str
    source_name: str | None
    participant_id: int | None
    fps: int
    observation: Any
    """The reset observation (observation 0 of N+1): its dtype and shape hold for the episode."""
    started_at: float
    policy_id: int | None = None
    assignment_id: int | None = None
    """A study assignment whose practice game this is: the episode is flagged `"practice":
    true` and becomes the assignment's `played_episode_id`."""


@dataclass(frozen=True)
class StepRecord:
    index: int
    action: Any
    reward: float
    terminated: bool
    truncated: bool
    observation: Any
    """The observation the action was taken in (observation `index` of N+1)."""
    input_id: int
    seen_seq: int
    wall_time: float
    info: dict[str, Any]


@dataclass(frozen=True)
class EpisodeEnd:
    episode_id: str
    status: EpisodeStatus
    """`completed`, `interrupted` or `abandoned`."""
    score: float
    steps: int
    final_observation: Any
    """The observation after the last step (observation N of N+1)."""
    ended_at: float
    flags: dict[str, Any]
    """Why an episode ended early, e.g. {"ended_by": "stop"}."""


class EpisodeSink(Protocol):
    """Where a session's episode goes; every call returns at once (no database I/O inline)."""

    def start_episode(self, start: EpisodeStart) -> None: ...

    def append_step(self, episode_id: str, step: StepRecord) -> None: ...

    def add_event(self, episode_id: str, kind: str, step: int, detail: dict[str, Any]) -> None: ...

    def finish_episode(self, end: EpisodeEnd) -> None: ...


class DiscardSink:
    """A sink that keeps nothing: what staff watch (a policy playing, a replay) is not data."""

    def start_episode(self, start: EpisodeStart) -> None:
        pass

    def append_step(self, episode_id: str, step: StepRecord) -> None:
        pass

    def add_event(self, episode_id: str, kind: str, step: int, detail: dict[str, Any]) -> None:
        pass

    def finish_episode(self, end: EpisodeEnd) -> None:
        pass


@dataclass(frozen=True)
class EpisodeHistory:
    """What a recorded, unfinished episode is rebuilt from on another server process (its
    owner died): the seed and the actions stored so far, replayed by `PlaySession.replay`
    (the games are deterministic from seed and actions), checked against the stored rewards
    and the stored observation of the last step."""

    episode_id: str
    game: str
    seed: int
    participant_id: int | None
    actions: list[Any]
    rewards: list[float]
    last_observation: Any
    """The stored observation of the last step (the one its action was taken in), or None when
    no step was stored: the replay must reproduce it exactly."""
    last_input_id: int
    first_seq: int
    """Above every frame seq the dead process can have sent, so a client's seqs keep rising."""
    previous_instance: str | None
    previous_status: str
