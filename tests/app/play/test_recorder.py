"""The recorder on SQLite and PostgreSQL: batched writes while an episode runs, the final
fields when it ends, and the start-up hook that marks a dead server's episodes interrupted."""

from __future__ import annotations

import asyncio
import logging
import re
import threading
import time
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine, event, func, select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app.db import make_session_factory
from app.models import (
    Assignment,
    Episode,
    EpisodeEvent,
    EpisodeSource,
    EpisodeStatus,
    Participant,
    Policy,
    ServerInstance,
    Step,
    Study,
)
from app.play import recorder as recorder_module
from app.play.actors import BotActor
from app.play.episode import EpisodeEnd, EpisodeStart, StepRecord
from app.play.recorder import Recorder, interrupt_orphaned_episodes, start_recorder
from app.play.session import FastClock, PlaySession
from games import GAMES

APPLE = GAMES["apple"]


def step_count(engine: Engine, episode_id: str) -> int:
    with make_session_factory(engine)() as session:
        return int(
            session.scalar(
                select(func.count()).select_from(Step).where(Step.episode_id == episode_id)
            )
            or 0
        )


def utc(moment: datetime) -> datetime:
    """A stored time as an aware UTC datetime (SQLite gives them back naive)."""
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


def test_steps_reach_the_database_while_the_episode_runs(migrated_engine: Engine) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05)
    recorder.start()
    observation = np.arange(8, dtype=np.float32)
    recorder.start_episode(
        EpisodeStart("e1", "apple", "0", 9, "human", None, None, 30, observation, time.time())
    )
    for index in range(40):
        recorder.append_step(
            "e1",
            StepRecord(index, 5, 1.0, False, False, observation + index, 3, 2, time.time(), {}),
        )
    recorder.add_event("e1", "pause", 40, {"reason": "hidden"})
    assert recorder.wait_idle()
    with factory() as session:
        episode = session.get(Episode, "e1")
        assert episode is not None
        assert (episode.status, episode.steps, episode.seed) == (EpisodeStatus.RUNNING, 40, 9)
        assert (episode.observation_dtype, episode.observation_shape) == ("<f4", [8])
        last = session.get(Step, ("e1", 39))
        assert last is not None and (last.action, last.input_id, last.seen_seq) == (5, 3, 2)
        np.testing.assert_array_equal(np.frombuffer(last.observation, "<f4"), observation + 39)
        (event,) = session.scalars(select(EpisodeEvent)).all()
        assert (event.kind, event.step, event.detail) == ("pause", 40, {"reason": "hidden"})
    recorder.stop()


def test_each_episodes_step_count_counts_its_own_steps_only(migrated_engine: Engine) -> None:
    """A write of one episode's steps moves only that episode's count: a game with fewer
    steps, or none yet, written in the same or a later batch keeps its own."""
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05)
    recorder.start()
    observation = np.zeros(8, dtype=np.float32)
    for episode_id in ("long", "short", "none"):
        recorder.start_episode(
            EpisodeStart(episode_id, "apple", "0", 1, "human", None, None, 30, observation, 0.0)
        )
    for index in range(12):
        record = StepRecord(index, 1, 0.0, False, False, observation, 0, 0, 1.0, {})
        recorder.append_step("long", record)
        if index < 3:
            recorder.append_step("short", record)
    assert recorder.wait_idle()
    counts = {e: step_count(migrated_engine, e) for e in ("long", "short", "none")}
    with factory() as session:
        stored = {e: session.get_one(Episode, e).steps for e in ("long", "short", "none")}
    recorder.stop()
    assert counts == {"long": 12, "short": 3, "none": 0}
    assert stored == counts


def test_an_episode_row_starts_with_every_field_of_its_start(migrated_engine: Engine) -> None:
    factory = make_session_factory(migrated_engine)
    with factory() as session:
        policy = Policy(name="p", game="apple", algorithm="dqn", path="policies/p.pt")
        session.add(policy)
        session.commit()
        policy_id = policy.id
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05)
    recorder.start()
    observation = np.zeros(8, dtype=np.float32)
    started = 1_700_000_000.0
    recorder.start_episode(
        EpisodeStart("bot-1", "apple", "0", 5, "bot", "humanlike", None, 30, observation, started)
    )
    recorder.start_episode(
        EpisodeStart(
            "policy-1",
            "apple",
            "0",
            6,
            "policy",
            "p",
            None,
            60,
            observation,
            started + 1,
            policy_id=policy_id,
        )  # fmt: skip
    )
    assert recorder.wait_idle()
    recorder.stop()
    with factory() as session:
        bot, played = session.get_one(Episode, "bot-1"), session.get_one(Episode, "policy-1")
        assert (bot.source, bot.bot_name, bot.policy_id, bot.fps, bot.seed) == (
            EpisodeSource.BOT, "humanlike", None, 30, 5)  # fmt: skip
        assert (played.source, played.bot_name, played.policy_id, played.fps) == (
            EpisodeSource.POLICY, None, policy_id, 60)  # fmt: skip
        for episode in (bot, played):
            assert (episode.status, episode.steps) == (EpisodeStatus.RUNNING, 0)
        assert utc(bot.started_at).timestamp() == pytest.approx(started)
        assert utc(played.started_at).timestamp() == pytest.approx(started + 1)
        assert (bot.flags, played.flags) == ({"source_name": "humanlike"}, {"source_name": "p"})


def test_a_finished_session_has_its_final_fields(migrated_engine: Engine) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05)
    recorder.start()

    async def play() -> PlaySession:
        actor = BotActor(APPLE, "humanlike", seed=4)
        session = PlaySession(APPLE, actor, recorder, seed=4, clock=FastClock())
        session.start()
        await session.done.wait()
        return session

    played = asyncio.run(play())
    recorder.stop()
    with factory() as session:
        episode = session.get(Episode, played.episode_id)
        assert episode is not None
        assert episode.status == EpisodeStatus.COMPLETED
        assert episode.steps == step_count(migrated_engine, played.episode_id) == 900
        # The bot scores, so the stored score is a real number computed from its steps.
        rewards = session.scalars(
            select(Step.reward).where(Step.episode_id == played.episode_id).order_by(Step.index)
        ).all()
        assert episode.score == played.score == APPLE.score(list(rewards), [{}] * len(rewards))
        assert episode.score > 0
        assert episode.final_observation is not None and episode.ended_at is not None
        assert episode.server_instance == "this"


def test_start_up_marks_a_dead_servers_running_episodes_interrupted(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    dead = Recorder(factory, server_instance="dead", flush_interval_s=0.05)
    alive = Recorder(factory, server_instance="alive", flush_interval_s=0.05)
    observation = np.zeros(8, dtype=np.float32)
    for recorder, episode_id in ((dead, "orphan"), (alive, "live")):
        recorder.start()
        recorder.start_episode(
            EpisodeStart(episode_id, "apple", "0", 1, "human", None, None, 30, observation, 0.0)
        )
        for index in range(5):
            reward = 1.0 if index % 2 else 0.0
            step = StepRecord(index, 4, reward, False, False, observation, 0, 0, 100.0 + index, {})
            recorder.append_step(episode_id, step)
        recorder.stop()

    assert interrupt_orphaned_episodes(factory, "alive") == 1
    with factory() as session:
        orphan = session.get(Episode, "orphan")
        live = session.get(Episode, "live")
        assert orphan is not None and live is not None
        assert orphan.status == EpisodeStatus.INTERRUPTED
        assert (orphan.steps, orphan.score) == (5, 2.0)
        assert orphan.flags["ended_by"] == "server_died"
        assert orphan.ended_at is not None and orphan.ended_at.timestamp() == 104.0
        assert live.status == EpisodeStatus.RUNNING
    assert interrupt_orphaned_episodes(factory, "alive") == 0


def test_an_episode_the_database_refuses_does_not_take_others_down(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.2)
    observation = np.zeros(8, dtype=np.float32)
    # Both episodes land in one batch; the first names a participant that does not exist.
    for episode_id, participant_id in (("refused", 999_999), ("kept", None)):
        recorder.start_episode(
            EpisodeStart(
                episode_id, "apple", "0", 1, "human", None, participant_id, 30, observation, 0.0
            )
        )
        recorder.append_step(
            episode_id, StepRecord(0, 4, 0.0, False, False, observation, 0, 0, 1.0, {})
        )
    recorder.start()
    recorder.stop()
    with factory() as session:
        assert session.get(Episode, "refused") is None
        kept = session.get(Episode, "kept")
        assert kept is not None and kept.steps == 1


class Outage:
    """Makes the next `failures` INSERTs on `engine` fail as an unreachable database does."""

    def __init__(self, engine: Engine, failures: int) -> None:
        self.engine = engine
        self.failures_left = failures
        self.refused = 0
        event.listen(engine, "before_cursor_execute", self._fail)

    def _fail(self, *args: Any) -> None:
        statement = args[2]
        if self.failures_left > 0 and statement.lstrip().upper().startswith("INSERT"):
            self.failures_left -= 1
            self.refused += 1
            raise OperationalError(statement, None, ConnectionRefusedError("database is down"))

    def end(self) -> None:
        event.remove(self.engine, "before_cursor_execute", self._fail)


@pytest.fixture
def outage(migrated_engine: Engine) -> Iterator[Outage]:
    cut = Outage(migrated_engine, failures=0)
    yield cut
    cut.end()


def queue_episode(recorder: Recorder, episode_id: str, steps: int) -> None:
    observation = np.zeros(8, dtype=np.float32)
    recorder.start_episode(
        EpisodeStart(episode_id, "apple", "0", 1, "human", None, None, 30, observation, 0.0)
    )
    for index in range(steps):
        step = StepRecord(index, 4, 1.0, False, index == steps - 1, observation, 0, 0, 1.0, {})
        recorder.append_step(episode_id, step)
    recorder.add_event(episode_id, "pause", 3, {"reason": "hidden"})
    recorder.finish_episode(
        EpisodeEnd(episode_id, "completed", float(steps), steps, observation, 2.0, {})
    )


def test_a_database_outage_loses_no_step(migrated_engine: Engine, outage: Outage) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05)
    queue_episode(recorder, "through-outage", 30)
    outage.failures_left = 3  # the first three writes find the database down
    recorder.start()
    assert recorder.wait_idle(timeout=20)
    recorder.stop()
    assert (outage.refused, outage.failures_left) == (3, 0)
    assert step_count(migrated_engine, "through-outage") == 30
    assert recorder.steps_written == 30
    with factory() as session:
        episode = session.get(Episode, "through-outage")
        assert episode is not None
        assert (episode.status, episode.steps, episode.score) == (EpisodeStatus.COMPLETED, 30, 30)
        (pause,) = session.scalars(select(EpisodeEvent)).all()
        assert (pause.kind, pause.step) == ("pause", 3)


def test_what_queues_within_one_interval_is_written_in_one_transaction_and_one_insert(
    migrated_engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05)
    batches: list[int] = []
    write = recorder._write

    def counted_write(batch: Any) -> None:
        batches.append(len(batch))
        write(batch)

    monkeypatch.setattr(recorder, "_write", counted_write)
    step_inserts: list[int] = []
    commits: list[None] = []

    def on_execute(_conn: Any, _cursor: Any, statement: str, params: Any, *rest: Any) -> None:
        if statement.lstrip().upper().startswith("INSERT INTO STEPS"):
            step_inserts.append(len(params) if isinstance(params, list) else 1)

    def on_commit(_conn: Any) -> None:
        commits.append(None)

    event.listen(migrated_engine, "before_cursor_execute", on_execute)
    event.listen(migrated_engine, "commit", on_commit)
    try:
        # Two episodes queued before the writer starts: one batch (2 starts, 2 × 40 steps,
        # 2 events, 2 ends), its steps in one INSERT, one commit.
        queue_episode(recorder, "first", 40)
        queue_episode(recorder, "second", 40)
        recorder.start()
        assert recorder.wait_idle()
        assert batches == [2 + 80 + 2 + 2]
        assert sum(step_inserts) == 80 and len(step_inserts) == 1
        assert len(commits) == 1
        # Nothing queued: the writer wakes each interval but writes nothing.
        time.sleep(0.2)
        assert len(batches) == 1 and len(commits) == 1
    finally:
        recorder.stop()
        event.remove(migrated_engine, "before_cursor_execute", on_execute)
        event.remove(migrated_engine, "commit", on_commit)
    assert step_count(migrated_engine, "first") == step_count(migrated_engine, "second") == 40


def retry_pauses(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    """The recorder's retry pauses (0.2 s and longer) from now on, each recorded and cut short
    to 10 ms."""
    real_sleep = time.sleep
    pauses: list[float] = []

    def quick_sleep(seconds: float) -> None:
        if seconds >= 0.2:
            pauses.append(seconds)
        real_sleep(0.01)

    monkeypatch.setattr(recorder_module.time, "sleep", quick_sleep)
    return pauses


def test_a_stalled_recorder_says_why_backs_off_step_by_step_and_recovers(
    migrated_engine: Engine, outage: Outage, monkeypatch: pytest.MonkeyPatch
) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05, stall_after_s=0.0)
    real_sleep = time.sleep  # the recorder's sleeps are cut short, this test's are not
    pauses = retry_pauses(monkeypatch)
    assert recorder.stalled() is None
    queue_episode(recorder, "stalling", 5)
    outage.failures_left = 12
    reasons: list[str] = []
    recorder.start()
    deadline = time.monotonic() + 20
    while outage.failures_left > 0 and time.monotonic() < deadline:
        reason = recorder.stalled()
        if reason is not None:
            reasons.append(reason)
        real_sleep(0.002)
    assert recorder.wait_idle(timeout=20)
    recorder.stop()
    assert reasons, "stalled() never said the writes were failing"
    assert all(re.fullmatch(r"writes failing for \d+ s: database is down", r) for r in reasons)
    assert recorder.stalled() is None  # written again: no longer stalled
    assert pauses[:12] == pytest.approx([min(0.2 * n, 2.0) for n in range(1, 13)])
    assert step_count(migrated_engine, "stalling") == 5


# -- the sweep of orphaned episodes ------------------------------------------------------------


def stored_episode(
    factory: sessionmaker[Session],
    episode_id: str,
    owner: str | None,
    *,
    game: str = "apple",
    started_at: float = 50.0,
    stored_steps: Sequence[tuple[int, float, float]] = (),
    ended_at: datetime | None = None,
    flags: dict[str, Any] | None = None,
) -> None:
    """A running episode as a server process left it, and its steps, (index, reward, wall
    time) each, stored in the order given."""
    with factory() as session, session.begin():
        session.add(
            Episode(
                id=episode_id,
                game=game,
                game_version="0",
                seed=1,
                source=EpisodeSource.HUMAN,
                status=EpisodeStatus.RUNNING,
                started_at=datetime.fromtimestamp(started_at, UTC),
                ended_at=ended_at,
                flags=dict(flags or {}),
                server_instance=owner,
            )
        )
    for index, reward, wall_time in stored_steps:
        with factory() as session, session.begin():
            session.add(
                Step(
                    episode_id=episode_id,
                    index=index,
                    observation=b"",
                    action=4,
                    reward=reward,
                    terminated=False,
                    truncated=False,
                    wall_time=wall_time,
                    info={},
                )
            )


def registered_owner(factory: sessionmaker[Session], owner: str, age_s: float) -> None:
    """A server process of another host whose last heartbeat is `age_s` old."""
    beat = datetime.now(UTC) - timedelta(seconds=age_s)
    with factory() as session, session.begin():
        session.add(
            ServerInstance(id=owner, host="another-host", pid=1, started_at=beat, heartbeat_at=beat)
        )


def swept_fields(factory: sessionmaker[Session], episode_id: str) -> tuple[Any, ...]:
    """What the sweep decides of an episode: status, steps, score, end (seconds), flags."""
    with factory() as session:
        episode = session.get_one(Episode, episode_id)
        ended = utc(episode.ended_at).timestamp() if episode.ended_at else None
        return (episode.status, episode.steps, episode.score, ended, episode.flags)


def statuses(factory: sessionmaker[Session]) -> dict[str, EpisodeStatus]:
    with factory() as session:
        return {e.id: e.status for e in session.scalars(select(Episode))}


RUNNING, INTERRUPTED = EpisodeStatus.RUNNING, EpisodeStatus.INTERRUPTED
DIED = {"ended_by": "server_died"}


def test_the_start_up_sweep_interrupts_the_running_episodes_of_dead_owners_and_only_those(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    registered_owner(factory, "peer", age_s=0.5)
    registered_owner(factory, "stale", age_s=60.0)
    # Its steps stored out of order: the episode ends at its last step by index (wall time 102).
    stored_episode(
        factory,
        "of-a-dead-owner",
        "dead",
        stored_steps=[(2, 1.0, 102.0), (0, 0.0, 100.0), (1, 1.0, 101.0)],
        flags={"source_name": "humanlike"},
    )
    stored_episode(factory, "of-no-owner", None, started_at=60.0)  # no step: ends at its start
    stored_episode(factory, "of-a-stale-owner", "stale", stored_steps=[(0, 1.0, 71.0)])
    # A game no longer served: its steps are counted, it has no score.
    retired_steps = [(0, 1.0, 81.0), (1, 1.0, 82.0)]
    stored_episode(factory, "of-a-retired-game", "dead", game="retired", stored_steps=retired_steps)
    ended = datetime.fromtimestamp(90.0, UTC)
    stored_episode(factory, "finished", "dead", stored_steps=[(0, 1.0, 89.0)], ended_at=ended)
    with factory() as session, session.begin():
        finished = session.get_one(Episode, "finished")
        finished.status, finished.steps, finished.score = EpisodeStatus.COMPLETED, 3, 7.0
    stored_episode(factory, "of-this-process", "me", stored_steps=[(0, 1.0, 91.0)])
    stored_episode(factory, "of-a-live-peer", "peer", stored_steps=[(0, 1.0, 92.0)])
    with factory() as session, session.begin():
        session.add(
            EpisodeEvent(episode_id="of-a-dead-owner", step=1, kind="pause", wall_time=101.5)
        )

    assert interrupt_orphaned_episodes(factory, "me") == 4
    expected = {
        "of-a-dead-owner": (INTERRUPTED, 3, 2.0, 102.0, {"source_name": "humanlike", **DIED}),
        "of-no-owner": (INTERRUPTED, 0, None, 60.0, DIED),
        "of-a-stale-owner": (INTERRUPTED, 1, 1.0, 71.0, DIED),
        "of-a-retired-game": (INTERRUPTED, 2, None, 82.0, DIED),
        "finished": (EpisodeStatus.COMPLETED, 3, 7.0, 90.0, {}),
        "of-this-process": (RUNNING, 0, None, None, {}),
        "of-a-live-peer": (RUNNING, 0, None, None, {}),
    }
    assert {episode_id: swept_fields(factory, episode_id) for episode_id in expected} == expected
    with factory() as session:  # what was recorded of them stays
        assert step_count(migrated_engine, "of-a-dead-owner") == 3
        (pause,) = session.scalars(select(EpisodeEvent)).all()
        assert (pause.episode_id, pause.kind) == ("of-a-dead-owner", "pause")

    # Swept again: nothing is left to mark, and nothing marked changes.
    assert interrupt_orphaned_episodes(factory, "me") == 0
    assert {episode_id: swept_fields(factory, episode_id) for episode_id in expected} == expected


def test_a_sweep_takes_an_owner_for_alive_while_its_heartbeat_is_younger_than_the_given_age(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    registered_owner(factory, "slow", age_s=30.0)
    stored_episode(factory, "of-a-slow-owner", "slow")
    assert interrupt_orphaned_episodes(factory, "me", stale_after_s=60.0) == 0
    assert statuses(factory) == {"of-a-slow-owner": RUNNING}
    assert interrupt_orphaned_episodes(factory, "me", stale_after_s=10.0) == 1
    assert statuses(factory) == {"of-a-slow-owner": INTERRUPTED}


def test_the_periodic_sweep_interrupts_only_registered_dead_owners_and_forgets_them(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    registered_owner(factory, "peer", age_s=0.5)
    registered_owner(factory, "stale", age_s=60.0)
    stored_episode(factory, "of-a-stale-owner", "stale", stored_steps=[(0, 1.0, 71.0)])
    stored_episode(factory, "of-a-live-peer", "peer")
    stored_episode(factory, "of-a-job", "a-recorder-that-never-beats")
    stored_episode(factory, "of-no-owner", None)

    assert interrupt_orphaned_episodes(factory, "me", registered_only=True) == 1
    assert swept_fields(factory, "of-a-stale-owner") == (INTERRUPTED, 1, 1.0, 71.0, DIED)
    assert statuses(factory) == {
        "of-a-stale-owner": INTERRUPTED,
        "of-a-live-peer": RUNNING,
        "of-a-job": RUNNING,
        "of-no-owner": RUNNING,
    }
    with factory() as session:  # the dead owner's row is gone, the live one's kept
        assert set(session.scalars(select(ServerInstance.id))) == {"peer"}
    # Owners that never had a row are left to a start-up sweep.
    assert interrupt_orphaned_episodes(factory, "me") == 2
    assert statuses(factory)["of-a-job"] == statuses(factory)["of-no-owner"] == INTERRUPTED


class FlakySweep:
    """Stands in for `interrupt_orphaned_episodes` inside the recorder: its first `failures`
    calls find the database down; later ones sweep, each held until `gate` is set, if given."""

    def __init__(
        self,
        monkeypatch: pytest.MonkeyPatch,
        failures: int = 0,
        gate: threading.Event | None = None,
    ) -> None:
        self.failures_left = failures
        self.calls = 0
        self.gate = gate
        self.sweeping = threading.Event()
        monkeypatch.setattr(recorder_module, "interrupt_orphaned_episodes", self)

    def __call__(self, session_factory: sessionmaker[Session], server_instance: str) -> int:
        self.calls += 1
        if self.failures_left > 0:
            self.failures_left -= 1
            raise OperationalError("SELECT", None, ConnectionRefusedError("database is down"))
        self.sweeping.set()
        if self.gate is not None:
            self.gate.wait()
        return interrupt_orphaned_episodes(session_factory, server_instance)


def test_a_sweep_put_off_by_an_outage_is_retried_with_growing_pauses_until_it_runs(
    migrated_engine: Engine, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    factory = make_session_factory(migrated_engine)
    stored_episode(factory, "orphan", "dead")
    sweep = FlakySweep(monkeypatch, failures=12)
    pauses = retry_pauses(monkeypatch)
    recorder = Recorder(factory, server_instance="me", flush_interval_s=0.05)
    with caplog.at_level(logging.INFO, logger=recorder_module.__name__):
        recorder.start(sweep_orphans_first=True)
        assert recorder.wait_idle(timeout=20)
        recorder.stop()
    assert sweep.calls == 13
    assert pauses == pytest.approx([min(0.2 * n, 2.0) for n in range(1, 13)])
    assert statuses(factory) == {"orphan": INTERRUPTED}
    assert "database back: 1 orphaned episodes marked interrupted" in caplog.messages


def test_a_service_started_while_the_database_is_down_sweeps_once_it_returns(
    migrated_engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    factory = make_session_factory(migrated_engine)
    stored_episode(factory, "orphan", "dead")
    sweep = FlakySweep(monkeypatch, failures=1)  # down at start-up, back for the writer
    recorder = start_recorder(factory, "me")
    try:
        assert recorder.wait_idle()
    finally:
        recorder.stop()
    assert sweep.calls == 2
    assert swept_fields(factory, "orphan") == (INTERRUPTED, 0, None, 50.0, DIED)


def test_a_service_started_with_the_database_up_sweeps_before_it_records(
    migrated_engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    factory = make_session_factory(migrated_engine)
    stored_episode(factory, "orphan", "dead")
    stored_episode(factory, "of-no-owner", None)
    stored_episode(factory, "of-this-process", "me")
    sweep = FlakySweep(monkeypatch)
    recorder = start_recorder(factory, "me", stall_after_s=3.0)
    try:
        # Swept by the time start_recorder returns.
        assert statuses(factory) == {
            "orphan": INTERRUPTED,
            "of-no-owner": INTERRUPTED,
            "of-this-process": RUNNING,
        }
        queue_episode(recorder, "new", 3)
    finally:
        recorder.stop()
    assert sweep.calls == 1  # the writer thread does not sweep again
    assert recorder.stall_after_s == 3.0
    with factory() as session:
        new = session.get_one(Episode, "new")
        assert (new.status, new.steps, new.server_instance) == (EpisodeStatus.COMPLETED, 3, "me")


# -- the writer thread ---------------------------------------------------------------------------


def test_the_writer_is_one_daemon_thread_named_recorder_however_often_it_is_started(
    migrated_engine: Engine,
) -> None:
    recorder = Recorder(make_session_factory(migrated_engine), "me", flush_interval_s=0.05)
    recorder.stop()  # never started: nothing to stop
    before = set(threading.enumerate())
    recorder.start()
    recorder.start()
    writers = [thread for thread in threading.enumerate() if thread not in before]
    try:
        assert [(thread.name, thread.daemon) for thread in writers] == [("recorder", True)]
    finally:
        recorder.stop()
    assert not writers[0].is_alive()
    recorder.stop()  # stopped twice: nothing more to do


def test_a_stopped_recorder_started_again_sweeps_and_records_again(migrated_engine: Engine) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, "me", flush_interval_s=0.05)
    recorder.start()
    queue_episode(recorder, "before", 3)
    recorder.stop()
    stored_episode(factory, "orphan", "dead")
    recorder.start(sweep_orphans_first=True)
    queue_episode(recorder, "after", 4)
    try:
        assert recorder.wait_idle()
    finally:
        recorder.stop()
    assert statuses(factory) == {
        "before": EpisodeStatus.COMPLETED,
        "orphan": INTERRUPTED,
        "after": EpisodeStatus.COMPLETED,
    }
    assert (step_count(migrated_engine, "before"), step_count(migrated_engine, "after")) == (3, 4)


def test_stopping_writes_everything_queued_at_once_and_a_plain_start_sweeps_nothing(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    stored_episode(factory, "of-a-job", "a-recorder-that-never-beats")
    # A long interval: stop() does not wait it out, it writes what is queued and returns.
    recorder = Recorder(factory, "me", flush_interval_s=5.0)
    recorder.start()
    queue_episode(recorder, "queued", 30)
    recorder.stop()
    assert step_count(migrated_engine, "queued") == 30
    with factory() as session:
        queued = session.get_one(Episode, "queued")
        assert (queued.status, queued.steps, queued.score) == (EpisodeStatus.COMPLETED, 30, 30.0)
        (pause,) = session.scalars(select(EpisodeEvent)).all()
        assert (pause.episode_id, pause.kind) == ("queued", "pause")
    assert statuses(factory)["of-a-job"] == RUNNING


def test_wait_idle_returns_only_once_what_was_queued_is_written(
    migrated_engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    recorder = Recorder(make_session_factory(migrated_engine), "me", flush_interval_s=0.05)
    writing, gate = threading.Event(), threading.Event()
    write = recorder._write

    def held_write(batch: Sequence[Any]) -> None:
        writing.set()
        gate.wait()
        write(batch)

    monkeypatch.setattr(recorder, "_write", held_write)
    queue_episode(recorder, "held", 5)
    recorder.start()
    try:
        assert writing.wait(timeout=20)
        # The batch is off the queue, not yet in the database: not idle.
        assert recorder.queued == 0
        assert recorder.wait_idle(timeout=0.1) is False
        assert step_count(migrated_engine, "held") == 0
    finally:
        gate.set()
    assert recorder.wait_idle()
    assert step_count(migrated_engine, "held") == 5
    recorder.stop()


def test_a_recorder_told_to_sweep_first_is_busy_until_the_sweep_is_done(
    migrated_engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    factory = make_session_factory(migrated_engine)
    stored_episode(factory, "orphan", "dead")
    gate = threading.Event()
    sweep = FlakySweep(monkeypatch, gate=gate)
    recorder = Recorder(factory, "me", flush_interval_s=0.05)
    recorder.start(sweep_orphans_first=True)
    try:
        assert sweep.sweeping.wait(timeout=20)
        assert recorder.wait_idle(timeout=0.1) is False
    finally:
        gate.set()
    try:
        assert recorder.wait_idle()
        assert statuses(factory) == {"orphan": INTERRUPTED}
        # Idle after a quiet spell, the writer still takes what comes.
        queue_episode(recorder, "later", 3)
        assert recorder.wait_idle()
    finally:
        recorder.stop()
    assert step_count(migrated_engine, "later") == 3


# -- what each write stores ------------------------------------------------------------------------


def test_every_field_of_a_step_is_stored(migrated_engine: Engine) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, "me", flush_interval_s=0.05)
    recorder.start()
    observation = np.zeros(8, dtype=np.float32)
    recorder.start_episode(
        EpisodeStart("fields", "apple", "0", 1, "human", None, None, 30, observation, 0.0)
    )
    # Input id and frame seq 0 mean none: stored as NULL.
    recorder.append_step(
        "fields", StepRecord(0, [1, 0], 0.5, False, True, observation, 0, 0, 123.25, {"lives": 2})
    )
    recorder.append_step(
        "fields", StepRecord(1, 3, -1.0, True, False, observation + 1, 7, 6, 124.5, {})
    )
    try:
        assert recorder.wait_idle()
    finally:
        recorder.stop()
    with factory() as session:
        rows = session.scalars(select(Step).order_by(Step.index)).all()
        assert [
            (s.index, s.action, s.reward, s.terminated, s.truncated, s.input_id, s.seen_seq)
            + (s.wall_time, s.info)
            for s in rows
        ] == [
            (0, [1, 0], 0.5, False, True, None, None, 123.25, {"lives": 2}),
            (1, 3, -1.0, True, False, 7, 6, 124.5, {}),
        ]
        np.testing.assert_array_equal(np.frombuffer(rows[1].observation, "<f4"), observation + 1)
        assert session.get_one(Episode, "fields").steps == 2


def test_an_ended_episode_keeps_its_start_flags_with_those_of_its_end(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, "me", flush_interval_s=0.05)
    recorder.start()
    observation = np.zeros(8, dtype=np.float32)
    final = np.arange(8, dtype=np.float32)
    recorder.start_episode(
        EpisodeStart("ended", "apple", "0", 1, "bot", "humanlike", None, 30, observation, 0.0)
    )
    for index in range(2):
        recorder.append_step(
            "ended", StepRecord(index, 4, 1.0, False, False, observation, 0, 0, 1.0, {})
        )
    recorder.finish_episode(
        EpisodeEnd(
            "ended", EpisodeStatus.INTERRUPTED, 2.5, 2, final, 1_700_000_100.0, {"ended_by": "stop"}
        )
    )
    recorder.stop()
    with factory() as session:
        ended = session.get_one(Episode, "ended")
        assert ended.ended_at is not None and ended.final_observation is not None
        assert (ended.status, ended.score, ended.steps, utc(ended.ended_at).timestamp()) == (
            INTERRUPTED, 2.5, 2, 1_700_000_100.0)  # fmt: skip
        assert ended.flags == {"source_name": "humanlike", "ended_by": "stop"}
        np.testing.assert_array_equal(np.frombuffer(ended.final_observation, "<f4"), final)


def test_the_end_of_an_episode_another_process_took_over_is_left_to_its_new_owner(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, "old", flush_interval_s=0.05)
    observation = np.zeros(8, dtype=np.float32)
    recorder.start()
    for episode_id in ("taken", "kept"):
        recorder.start_episode(
            EpisodeStart(episode_id, "apple", "0", 1, "human", None, None, 30, observation, 0.0)
        )
    recorder.stop()
    with factory() as session, session.begin():
        session.get_one(Episode, "taken").server_instance = "new"
    # Both ends in one batch, the taken-over episode's first.
    for episode_id in ("taken", "kept"):
        recorder.finish_episode(
            EpisodeEnd(
                episode_id, EpisodeStatus.COMPLETED, 1.0, 1, observation, 2.0, {"ended_by": "stop"}
            )
        )
    recorder.start()
    recorder.stop()
    with factory() as session:
        taken, kept = session.get_one(Episode, "taken"), session.get_one(Episode, "kept")
        assert (taken.status, taken.ended_at, taken.server_instance, taken.flags) == (
            RUNNING, None, "new", {})  # fmt: skip
        assert (kept.status, kept.steps, kept.flags) == (
            EpisodeStatus.COMPLETED, 1, {"ended_by": "stop"})  # fmt: skip


def test_a_practice_game_is_flagged_and_becomes_its_assignments_played_game(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    with factory() as session, session.begin():
        study = Study(name="practice", game="apple", clip_seconds=5.0, seed=1)
        participants = [Participant(token_hash=f"hash-{n}") for n in range(2)]
        session.add_all([study, *participants])
        session.flush()
        assignments = [
            Assignment(study_id=study.id, participant_id=p.id, seed=1, token=f"token-{p.id}")
            for p in participants
        ]
        session.add_all(assignments)
        session.flush()
        player = participants[0].id
        practice_id, other_id = (assignment.id for assignment in assignments)
    recorder = Recorder(factory, "me", flush_interval_s=0.05)
    recorder.start()
    observation = np.zeros(8, dtype=np.float32)
    recorder.start_episode(
        EpisodeStart(
            "practice-game",
            "apple",
            "0",
            1,
            "human",
            None,
            player,
            30,
            observation,
            0.0,
            assignment_id=practice_id,
        )  # fmt: skip
    )
    recorder.start_episode(
        EpisodeStart("free-game", "apple", "0", 2, "human", None, player, 30, observation, 0.0)
    )
    recorder.stop()
    with factory() as session:
        assert session.get_one(Assignment, practice_id).played_episode_id == "practice-game"
        assert session.get_one(Assignment, other_id).played_episode_id is None
        assert session.get_one(Episode, "practice-game").flags == {"practice": True}
        assert session.get_one(Episode, "free-game").flags == {}
