"""The recorder on SQLite and PostgreSQL: batched writes while an episode runs, the final
fields when it ends, and the start-up hook that marks a dead server's episodes interrupted."""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine, event, func, select
from sqlalchemy.exc import OperationalError

from app.db import make_session_factory
from app.models import Episode, EpisodeEvent, EpisodeSource, EpisodeStatus, Policy, Step
from app.play import recorder as recorder_module
from app.play.actors import BotActor
from app.play.episode import EpisodeEnd, EpisodeStart, StepRecord
from app.play.recorder import Recorder, interrupt_orphaned_episodes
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

    def utc(moment: datetime) -> datetime:
        return moment if moment.tzinfo else moment.replace(tzinfo=UTC)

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


def test_a_stalled_recorder_says_why_backs_off_step_by_step_and_recovers(
    migrated_engine: Engine, outage: Outage, monkeypatch: pytest.MonkeyPatch
) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05, stall_after_s=0.0)
    real_sleep = time.sleep
    pauses: list[float] = []

    def quick_sleep(seconds: float) -> None:  # the retry pauses, recorded and cut short
        if seconds >= 0.2:
            pauses.append(seconds)
        real_sleep(0.01)

    monkeypatch.setattr(recorder_module.time, "sleep", quick_sleep)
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
