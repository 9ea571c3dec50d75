"""The recorder: every step of every live episode goes to the database in batched writes.

Play sessions call the `EpisodeSink` methods (`start_episode`, `append_step`, `add_event`,
`finish_episode`) from the event loop; each call only appends to a queue. One writer thread
drains the queue every `flush_interval_s` (0.25 s by default) and writes what it took in one
transaction: new `episodes` rows, the `steps` rows as one multi-row insert, `episode_events`,
the running step count of each episode, and the final fields of finished episodes. So no step
older than about a quarter of a second lives only in memory, and the game loop never waits on
the database. One writer for all sessions also suits SQLite's single writer.

Observations are stored as `numpy.ndarray.tobytes()` with the dtype and shape in the episode
row; the N+1-th observation goes to `episodes.final_observation` when the episode ends.

`start_recorder` (the web service's start-up) first runs `interrupt_orphaned_episodes`: episodes
a dead server process left `running` become `interrupted`, with their step count and score
recomputed from the stored steps; the episodes of live peer processes (several web processes on
one PostgreSQL, `app.play.instances`) are left alone. An episode another process took over
(`app.play.rebuild`) is that process's: this recorder no longer writes its end, and its steps
would collide with the new owner's on the steps' primary key, so none is recorded twice.
When the database is unreachable at start-up the service still starts (`/healthz` then says
`"db":"down"`), and the writer thread runs the hook first thing once the database returns.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, cast

import numpy as np
from sqlalchemy import Table, delete, insert, select, update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.models import (
    Assignment,
    Episode,
    EpisodeEvent,
    EpisodeSource,
    EpisodeStatus,
    ServerInstance,
    Step,
)
from app.play.episode import EpisodeEnd, EpisodeStart, StepRecord
from app.play.instances import STALE_AFTER_S, live_instances
from games import GAMES

log = logging.getLogger(__name__)

FLUSH_INTERVAL_S = 0.25
MAX_RETRY_PAUSE_S = 2.0

# The tables of the hot path, for Core statements (a mapped class's `__table__` is typed as any
# FromClause; these are Tables).
_STEPS = cast(Table, Step.__table__)
_EPISODES = cast(Table, Episode.__table__)
_ASSIGNMENTS = cast(Table, Assignment.__table__)


@dataclass(frozen=True)
class _Event:
    episode_id: str
    kind: str
    step: int
    detail: dict[str, Any]
    wall_time: float


@dataclass(frozen=True)
class _Steps:
    episode_id: str
    step: StepRecord


_Operation = EpisodeStart | _Steps | _Event | EpisodeEnd


def observation_bytes(observation: Any) -> bytes:
    return np.ascontiguousarray(observation).tobytes()


def _timestamp(seconds: float) -> datetime:
    return datetime.fromtimestamp(seconds, UTC)


class Recorder:
    """The `EpisodeSink` of the web service: a queue and the thread that writes it out."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        server_instance: str,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        stall_after_s: float = 10.0,
    ) -> None:
        self.session_factory = session_factory
        self.server_instance = server_instance
        self.flush_interval_s = flush_interval_s
        self._queue: queue.Queue[_Operation | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._idle = threading.Event()
        self._idle.set()
        self._stopping = threading.Event()
        self._sweep_orphans_first = False
        self.steps_written = 0
        self.stall_after_s = stall_after_s
        self._failing_since: float | None = None
        self._last_error = ""

    # -- EpisodeSink ----------------------------------------------------------------------------

    def start_episode(self, start: EpisodeStart) -> None:
        self._put(start)

    def append_step(self, episode_id: str, step: StepRecord) -> None:
        self._put(_Steps(episode_id, step))

    def add_event(self, episode_id: str, kind: str, step: int, detail: dict[str, Any]) -> None:
        self._put(_Event(episode_id, kind, step, detail, time.time()))

    def finish_episode(self, end: EpisodeEnd) -> None:
        self._put(end)

    # -- health ---------------------------------------------------------------------------------

    def stalled(self) -> str | None:
        """Why the recorder is stalled (its writes have failed for `stall_after_s`), else None."""
        since = self._failing_since
        if since is None or time.monotonic() - since < self.stall_after_s:
            return None
        return f"writes failing for {time.monotonic() - since:.0f} s: {self._last_error}"

    @property
    def queued(self) -> int:
        """Operations waiting to be written."""
        return self._queue.qsize()

    # -- the writer thread ----------------------------------------------------------------------

    def start(self, sweep_orphans_first: bool = False) -> None:
        """Start the writer thread; with `sweep_orphans_first`, it first runs
        `interrupt_orphaned_episodes`, waiting out a database outage (see `start_recorder`)."""
        if self._thread is None:
            self._sweep_orphans_first = sweep_orphans_first
            if sweep_orphans_first:
                self._idle.clear()
            self._stopping.clear()
            self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Write everything queued, then stop the thread."""
        if self._thread is not None:
            self._stopping.set()
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until everything queued so far is written (tests, the CLI); False on timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._queue.empty() and self._idle.is_set():
                return True
            time.sleep(0.01)
        return False

    def _put(self, operation: _Operation) -> None:
        self._idle.clear()
        self._queue.put(operation)

    def _run(self) -> None:
        if self._sweep_orphans_first:
            self._sweep_orphans()
        stopping = False
        while not stopping:
            batch: list[_Operation] = []
            try:
                first = self._queue.get(timeout=self.flush_interval_s)
            except queue.Empty:
                self._idle.set()
                continue
            if first is not None:
                # Let the batch gather for one interval, then take it all at once: waking on
                # every operation (one per step of every session) would take the GIL from the
                # event loop hundreds of times a second.
                self._stopping.wait(self.flush_interval_s)
            item: _Operation | None = first
            while True:
                if item is None:
                    stopping = True
                    break
                batch.append(item)
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
            self._write_with_retries(batch)
            if self._queue.empty():
                self._idle.set()

    def _sweep_orphans(self) -> None:
        attempt = 0
        while not self._stopping.is_set():
            try:
                marked = interrupt_orphaned_episodes(self.session_factory, self.server_instance)
                log.info("database back: %d orphaned episodes marked interrupted", marked)
                return
            except OperationalError:
                attempt += 1
                time.sleep(min(0.2 * attempt, MAX_RETRY_PAUSE_S))

    def _write_with_retries(self, batch: Sequence[_Operation]) -> None:
        """Write a batch; wait out a database outage; isolate an episode whose rows are refused.

        While the database is unreachable or refuses writes (`OperationalError`: an outage,
        a full disk) the batch is retried with a growing pause and new steps queue up in memory:
        nothing is dropped; after `stall_after_s` of failures `stalled()` says why (`/healthz`
        answers 503, participants' new games are refused, players are told). Any other error is
        a problem of some episode's rows (say, a participant deleted meanwhile): each episode's
        operations are then written on their own, and only a failing episode's are dropped.
        """
        attempt = 0
        while True:
            try:
                self._write(batch)
                self._failing_since = None
                return
            except OperationalError as error:
                attempt += 1
                # The reason first: `stalled()` (another thread) reads it once the stamp is set.
                self._last_error = str(error.orig)[:200] if error.orig else str(error)[:200]
                if self._failing_since is None:
                    self._failing_since = time.monotonic()
                log.warning(
                    "recorder cannot write (attempt %d), retrying: %s", attempt, self._last_error
                )
                time.sleep(min(0.2 * attempt, MAX_RETRY_PAUSE_S))
            except Exception:
                log.exception("recorder batch refused; writing episode by episode")
                break
        by_episode: dict[str, list[_Operation]] = {}
        for operation in batch:
            by_episode.setdefault(operation.episode_id, []).append(operation)
        for episode_id, operations in by_episode.items():
            try:
                self._write(operations)
            except Exception:
                log.exception(
                    "recorder dropped %d operations of episode %s", len(operations), episode_id
                )

    def _write(self, batch: Sequence[_Operation]) -> None:
        starts = [op for op in batch if isinstance(op, EpisodeStart)]
        steps = [op for op in batch if isinstance(op, _Steps)]
        events = [op for op in batch if isinstance(op, _Event)]
        ends = [op for op in batch if isinstance(op, EpisodeEnd)]
        with self.session_factory() as session, session.begin():
            for start in starts:
                observation = np.asarray(start.observation)
                session.add(
                    Episode(
                        id=start.episode_id,
                        game=start.game,
                        game_version=start.game_version,
                        seed=start.seed,
                        source=EpisodeSource(start.source),
                        bot_name=start.source_name if start.source == "bot" else None,
                        policy_id=start.policy_id,
                        participant_id=start.participant_id,
                        status=EpisodeStatus.RUNNING,
                        steps=0,
                        fps=start.fps,
                        observation_dtype=observation.dtype.str,
                        observation_shape=list(observation.shape),
                        started_at=_timestamp(start.started_at),
                        flags=_start_flags(start),
                        server_instance=self.server_instance,
                    )
                )
            if starts:
                session.flush()
            for start in starts:
                if start.assignment_id is not None:
                    # The practice game of a study assignment: the latest one is its practice.
                    session.execute(
                        update(_ASSIGNMENTS)
                        .where(_ASSIGNMENTS.c.id == start.assignment_id)
                        .values(played_episode_id=start.episode_id)
                    )
            if steps:
                # Core statements on the session's connection: the ORM's bulk insert and update
                # paths cost several times more CPU per row, taken from the event loop's GIL.
                connection = session.connection()
                connection.execute(insert(_STEPS), [_step_row(op) for op in steps])
                counts: dict[str, int] = {}
                for op in steps:
                    counts[op.episode_id] = max(counts.get(op.episode_id, 0), op.step.index + 1)
                for episode_id, count in counts.items():
                    connection.execute(
                        update(_EPISODES)
                        .where(_EPISODES.c.id == episode_id, _EPISODES.c.steps < count)
                        .values(steps=count)
                    )
            if events:
                session.execute(
                    insert(EpisodeEvent),
                    [
                        {
                            "episode_id": op.episode_id,
                            "step": op.step,
                            "kind": op.kind,
                            "wall_time": op.wall_time,
                            "detail": op.detail,
                        }
                        for op in events
                    ],
                )
            for end in ends:
                episode = session.get(Episode, end.episode_id)
                if episode is None:
                    raise LookupError(f"episode {end.episode_id} ended before it was recorded")
                if episode.server_instance != self.server_instance:
                    # Another process took the episode over (its player resumed there, this
                    # process having been taken for dead): its end is that process's to write.
                    log.warning(
                        "episode %s belongs to server instance %s now; its end here is dropped",
                        end.episode_id,
                        episode.server_instance,
                    )
                    continue
                episode.status = EpisodeStatus(end.status)
                episode.score = end.score
                episode.steps = end.steps
                episode.ended_at = _timestamp(end.ended_at)
                episode.final_observation = observation_bytes(end.final_observation)
                episode.flags = {**(episode.flags or {}), **end.flags}
        self.steps_written += len(steps)


def _start_flags(start: EpisodeStart) -> dict[str, Any]:
    flags: dict[str, Any] = {}
    if start.source_name:
        flags["source_name"] = start.source_name
    if start.assignment_id is not None:
        flags["practice"] = True
    return flags


def _step_row(op: _Steps) -> dict[str, Any]:
    step = op.step
    return {
        "episode_id": op.episode_id,
        "index": step.index,
        "observation": observation_bytes(step.observation),
        "action": step.action,
        "reward": step.reward,
        "terminated": step.terminated,
        "truncated": step.truncated,
        "input_id": step.input_id or None,
        "seen_seq": step.seen_seq or None,
        "wall_time": step.wall_time,
        "info": step.info,
    }


def interrupt_orphaned_episodes(
    session_factory: sessionmaker[Session],
    server_instance: str,
    stale_after_s: float = STALE_AFTER_S,
    *,
    registered_only: bool = False,
) -> int:
    """Mark `interrupted` the episodes left `running` by dead server processes.

    An episode's owner is dead when no live `server_instances` row names it (`app.play.instances`:
    no row, a heartbeat older than `stale_after_s`, or a process of this host that no longer
    runs); the episodes of live processes, this one and its peers, are left alone. Their step
    count and score are recomputed from the steps that reached the database. Returns how many
    episodes were marked.

    `registered_only` (the periodic sweep of a running process) marks only the episodes of
    processes that have a row and are dead, and then deletes those rows: an owner with no row
    at all may be a recorder that does not beat (a `record_demos` job's), which only a start-up
    sweep takes for dead, as before several processes shared a database.
    """
    with session_factory() as session, session.begin():
        candidates = session.scalars(
            select(Episode).where(
                Episode.status == EpisodeStatus.RUNNING,
                (Episode.server_instance != server_instance) | Episode.server_instance.is_(None),
            )
        ).all()
        owners = {e.server_instance for e in candidates if e.server_instance is not None}
        alive = live_instances(session, server_instance, stale_after_s, ids=owners)
        orphans = [episode for episode in candidates if episode.server_instance not in alive]
        if registered_only:
            registered = set(
                session.scalars(select(ServerInstance.id).where(ServerInstance.id.in_(owners)))
            )
            orphans = [episode for episode in orphans if episode.server_instance in registered]
            dead = registered - alive
            if dead:
                session.execute(delete(ServerInstance).where(ServerInstance.id.in_(dead)))
        for episode in orphans:
            rows = session.execute(
                select(Step.reward, Step.info, Step.wall_time)
                .where(Step.episode_id == episode.id)
                .order_by(Step.index)
            ).all()
            episode.status = EpisodeStatus.INTERRUPTED
            episode.steps = len(rows)
            spec = GAMES.get(episode.game)
            if spec is not None and rows:
                episode.score = float(spec.score([r.reward for r in rows], [r.info for r in rows]))
            last_seen = rows[-1].wall_time if rows else None
            episode.ended_at = _timestamp(last_seen) if last_seen else episode.started_at
            episode.flags = {**(episode.flags or {}), "ended_by": "server_died"}
        return len(orphans)


def start_recorder(
    session_factory: sessionmaker[Session], server_instance: str, stall_after_s: float = 10.0
) -> Recorder:
    """The started recorder of a web server process (call `stop()` at shutdown).

    Episodes of dead processes become `interrupted` first; while the database is unreachable
    the service starts anyway and the writer thread marks them once the database returns.
    """
    try:
        interrupt_orphaned_episodes(session_factory, server_instance)
        database_was_down = False
    except OperationalError:
        log.warning(
            "database unreachable at start-up; orphaned episodes are marked when it returns"
        )
        database_was_down = True
    recorder = Recorder(session_factory, server_instance, stall_after_s=stall_after_s)
    recorder.start(sweep_orphans_first=database_was_down)
    return recorder
