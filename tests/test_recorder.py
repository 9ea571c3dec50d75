"""The recorder on SQLite and PostgreSQL: batched writes while an episode runs, the final
fields when it ends, and the start-up hook that marks a dead server's episodes interrupted."""

from __future__ import annotations

import asyncio
import time

import numpy as np
from sqlalchemy import Engine, func, select

from app.db import make_session_factory
from app.models import Episode, EpisodeEvent, EpisodeStatus, Step
from app.play.actors import HumanActor
from app.play.episode import EpisodeStart, StepRecord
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


def test_a_finished_session_has_its_final_fields(migrated_engine: Engine) -> None:
    factory = make_session_factory(migrated_engine)
    recorder = Recorder(factory, server_instance="this", flush_interval_s=0.05)
    recorder.start()

    async def play() -> PlaySession:
        actor = HumanActor(APPLE)
        actor.set_input(1, ["ArrowLeft"], None, seen=0)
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
        assert episode.score == played.score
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
