"""Several web processes on one database, in-process: which owners are alive, the sweep that
leaves live peers' episodes alone, and the rebuild of a dead process's episode by replay (its
checks against the stored steps, and the claim only one process wins). On SQLite and
PostgreSQL. The same with real processes behind the real proxy: tests/test_scaling.py."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import uuid
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, text

from app.db import make_session_factory
from app.models import Episode, EpisodeStatus, Participant, ServerInstance
from app.play import protocol
from app.play.episode import EpisodeEnd, StepRecord
from app.play.hub import Player, PlayHub
from app.play.instances import InstanceHeartbeat, live_instances, this_host
from app.play.rebuild import EpisodeStore
from app.play.recorder import Recorder, interrupt_orphaned_episodes
from games import GAMES
from tests.app.play.test_play_hub import FakeSocket, input_message, until

APPLE = GAMES["apple"]
RESUME_TIMEOUT_S = 60.0


class FrameSocket(FakeSocket):
    """A fake socket that also keeps the header of every frame the server sent."""

    def __init__(self) -> None:
        super().__init__()
        self.headers: list[tuple[int, int, int, int]] = []

    async def send_bytes(self, data: bytes) -> None:
        await super().send_bytes(data)
        self.headers.append(protocol.unpack_header(data))

    def ack_all(self) -> None:
        if self.headers:
            self.send({"type": "ack", "seq": self.headers[-1][0]})


def add_participant(engine: Engine) -> int:
    with make_session_factory(engine)() as session:
        participant = Participant(
            token_hash=f"hash-{uuid.uuid4().hex}", consent_at=datetime.now(UTC)
        )
        session.add(participant)
        session.commit()
        return participant.id


def register(engine: Engine, instance_id: str, *, host: str, pid: int, age_s: float) -> None:
    beat = datetime.now(UTC) - timedelta(seconds=age_s)
    with make_session_factory(engine)() as session:
        session.add(
            ServerInstance(id=instance_id, host=host, pid=pid, started_at=beat, heartbeat_at=beat)
        )
        session.commit()


def running_episode(engine: Engine, episode_id: str, owner: str) -> None:
    with make_session_factory(engine)() as session:
        session.add(
            Episode(
                id=episode_id,
                game="apple",
                game_version=APPLE.version,
                seed=1,
                source="human",
                status=EpisodeStatus.RUNNING,
                server_instance=owner,
            )
        )
        session.commit()


def status_of(engine: Engine, episode_id: str) -> str:
    with engine.connect() as connection:
        return str(
            connection.execute(
                text("SELECT status FROM episodes WHERE id = :id"), {"id": episode_id}
            ).scalar_one()
        )


def test_the_sweep_marks_only_the_episodes_of_dead_processes(migrated_engine: Engine) -> None:
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        owners = {
            "peer-alive": dict(host=this_host(), pid=sleeper.pid, age_s=0.5),
            "far-alive": dict(host="another-host", pid=1, age_s=0.5),
            "far-stale": dict(host="another-host", pid=1, age_s=30.0),
            "killed": dict(host=this_host(), pid=sleeper.pid, age_s=0.5),
        }
        for owner, row in owners.items():
            if owner != "killed":
                register(migrated_engine, owner, **row)  # type: ignore[arg-type]
            running_episode(migrated_engine, f"episode-of-{owner}", owner)
        running_episode(migrated_engine, "episode-of-nobody", "never-registered")
        factory = make_session_factory(migrated_engine)
        with factory() as session:
            assert live_instances(session, "me") == {"me", "peer-alive", "far-alive"}

        # The periodic sweep: only registered owners that are dead (and their rows go).
        assert interrupt_orphaned_episodes(factory, "me", registered_only=True) == 1
        assert status_of(migrated_engine, "episode-of-far-stale") == "interrupted"
        assert status_of(migrated_engine, "episode-of-nobody") == "running"
        # The start-up sweep: every dead owner, registered or not; live peers are left alone.
        assert interrupt_orphaned_episodes(factory, "me") == 2
        assert status_of(migrated_engine, "episode-of-nobody") == "interrupted"
        assert status_of(migrated_engine, "episode-of-killed") == "interrupted"
        assert status_of(migrated_engine, "episode-of-peer-alive") == "running"
        assert status_of(migrated_engine, "episode-of-far-alive") == "running"

        sleeper.kill()
        sleeper.wait()
        assert interrupt_orphaned_episodes(factory, "me") == 1  # known dead at once, by its pid
        assert status_of(migrated_engine, "episode-of-peer-alive") == "interrupted"
        with factory() as session:
            assert session.get(ServerInstance, "far-stale") is None
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_heartbeat_keeps_its_row_fresh_and_removes_it_when_it_stops(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    sweeps: list[int] = []
    heartbeat = InstanceHeartbeat(
        factory, "beating", every_s=0.05, sweep=lambda: sweeps.append(1), sweep_every_s=0.1
    )
    heartbeat.start()
    try:
        with factory() as session:
            first = session.get(ServerInstance, "beating")
            assert first is not None and first.host == this_host()
            first_beat = first.heartbeat_at

        async def wait_for_beats() -> None:
            await until(lambda: len(sweeps) >= 2, "two sweeps")

        asyncio.run(wait_for_beats())
        with factory() as session:
            row = session.get(ServerInstance, "beating")
            assert row is not None and row.heartbeat_at > first_beat
    finally:
        heartbeat.stop()
    with factory() as session:
        assert session.get(ServerInstance, "beating") is None


async def play_then_die(
    factory: Any, participant_id: int, seconds: float
) -> tuple[str, FrameSocket]:
    """A game on a hub whose process then 'dies': its recorder has written what it took, the
    session stops ticking, and nothing ends the episode (its owner has no row: dead)."""
    recorder = Recorder(factory, "dead-process", flush_interval_s=0.05)
    recorder.start()
    hub = PlayHub(recorder, GAMES)
    socket = FrameSocket()
    served = asyncio.create_task(hub.serve(socket, APPLE, Player(participant_id, True)))
    socket.send({"type": "start", "seed": 21})
    await until(lambda: bool(socket.of_type("episode")), "the episode")
    loop = asyncio.get_running_loop()
    deadline = loop.time() + seconds
    input_id = 0
    while loop.time() < deadline:
        input_id += 1
        socket.send(input_message(input_id, [["ArrowRight"], ["ArrowDown"], []][input_id % 3]))
        socket.ack_all()
        await asyncio.sleep(0.1)
    episode_id = socket.of_type("episode")[0]["episode"]
    session = hub.sessions[episode_id]
    session.pause("test")  # stops ticking; a SIGKILL would stop it without a word
    await asyncio.to_thread(recorder.stop)
    served.cancel()
    return episode_id, socket


def rebuilt_hub(factory: Any, instance_id: str) -> tuple[PlayHub, Recorder]:
    recorder = Recorder(factory, instance_id, flush_interval_s=0.05)
    recorder.start()
    store = EpisodeStore(factory, instance_id, RESUME_TIMEOUT_S)
    return PlayHub(recorder, GAMES, history_store=store), recorder


def test_a_dead_processs_episode_is_rebuilt_by_replay_and_goes_on_where_its_steps_end(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    participant_id = add_participant(migrated_engine)
    stranger_id = add_participant(migrated_engine)

    async def scenario() -> dict[str, Any]:
        episode_id, old_socket = await play_then_die(factory, participant_id, 1.0)
        stored = status_and_steps(migrated_engine, episode_id)[1]
        hub, recorder = rebuilt_hub(factory, "new-process")
        refused = FrameSocket()
        refused_task = asyncio.create_task(hub.serve(refused, APPLE, Player(stranger_id, True)))
        refused.send({"type": "resume", "episode": episode_id})
        await until(lambda: bool(refused.error_codes()), "the stranger's refusal")
        socket = FrameSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, Player(participant_id, True)))
        socket.send({"type": "resume", "episode": episode_id})
        await until(lambda: bool(socket.of_type("episode") or socket.error_codes()), "resume")
        await until(lambda: bool(socket.headers), "a frame")
        socket.send(input_message(2, ["ArrowUp"]))  # not above the last stored input id
        await until(lambda: "stale_input" in socket.error_codes(), "the stale input")
        socket.send(input_message(10_000, ["ArrowUp"]))
        await asyncio.sleep(0.5)
        socket.ack_all()
        socket.send({"type": "stop"})
        await until(lambda: bool(socket.of_type("end")), "the end")
        socket.drop()
        refused.drop()
        await served
        await refused_task
        await asyncio.to_thread(recorder.stop)
        return {
            "episode_id": episode_id,
            "stored_before": stored,
            "old_last_seq": old_socket.headers[-1][0],
            "resumed": socket.of_type("episode")[0],
            "first_header": socket.headers[0],
            "end": socket.of_type("end")[0],
            "stranger": refused.error_codes(),
        }

    outcome = asyncio.run(scenario())
    episode_id = outcome["episode_id"]
    assert outcome["stranger"] == ["unknown_episode"]
    assert outcome["stored_before"] > 20
    assert outcome["resumed"]["step"] == outcome["stored_before"]
    seq, step, _, flags = outcome["first_header"]
    assert step == outcome["stored_before"] and flags & protocol.FLAG_RESUMED
    assert seq > outcome["old_last_seq"]  # a client's seqs keep rising across processes
    status, steps, indices = status_and_steps(migrated_engine, episode_id)
    assert (status, steps) == ("abandoned", outcome["end"]["steps"])
    assert indices == list(range(steps)) and steps > outcome["stored_before"]
    with factory() as session:
        episode = session.get(Episode, episode_id)
        assert episode is not None and episode.server_instance == "new-process"
        assert episode.flags["ended_by"] == "stop"


def status_and_steps(engine: Engine, episode_id: str) -> tuple[str, int, list[int]]:
    with engine.connect() as connection:
        status, steps = connection.execute(
            text("SELECT status, steps FROM episodes WHERE id = :id"), {"id": episode_id}
        ).one()
        indices = [
            row[0]
            for row in connection.execute(
                text('SELECT "index" FROM steps WHERE episode_id = :id ORDER BY "index"'),
                {"id": episode_id},
            )
        ]
    return str(status), int(steps), indices


def test_a_replay_that_differs_from_the_stored_steps_is_refused_and_claims_nothing(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    participant_id = add_participant(migrated_engine)

    async def scenario() -> tuple[str, list[dict[str, Any]]]:
        episode_id, _ = await play_then_die(factory, participant_id, 0.6)
        with migrated_engine.begin() as connection:  # a stored reward the game never gave
            connection.execute(
                text('UPDATE steps SET reward = 7.5 WHERE episode_id = :id AND "index" = 3'),
                {"id": episode_id},
            )
        hub, recorder = rebuilt_hub(factory, "new-process")
        socket = FrameSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, Player(participant_id, True)))
        socket.send({"type": "resume", "episode": episode_id})
        await until(lambda: bool(socket.error_codes()), "the refusal")
        socket.drop()
        await served
        await asyncio.to_thread(recorder.stop)
        return episode_id, socket.of_type("error")

    episode_id, errors = asyncio.run(scenario())
    assert [error["code"] for error in errors] == ["not_replayable"]
    assert "step 3" in errors[0]["message"] and "7.5" in errors[0]["message"]
    with factory() as session:
        episode = session.get(Episode, episode_id)
        assert episode is not None and episode.server_instance == "dead-process"


def test_of_two_processes_claiming_one_episode_only_one_wins(migrated_engine: Engine) -> None:
    factory = make_session_factory(migrated_engine)
    participant_id = add_participant(migrated_engine)

    async def scenario() -> str:
        episode_id, _ = await play_then_die(factory, participant_id, 0.4)
        return episode_id

    episode_id = asyncio.run(scenario())
    first = EpisodeStore(factory, "first", RESUME_TIMEOUT_S)
    second = EpisodeStore(factory, "second", RESUME_TIMEOUT_S)
    histories = [store.load(episode_id, participant_id, APPLE) for store in (first, second)]
    assert [first.claim(histories[0]), second.claim(histories[1])] == [True, False]
    with factory() as session:
        episode = session.get(Episode, episode_id)
        assert episode is not None and episode.server_instance == "first"
    # The winner is alive (its heartbeat is fresh): nobody else may rebuild it now.
    register(migrated_engine, "first", host="another-host", pid=1, age_s=0.1)
    with pytest.raises(protocol.ProtocolError) as refused:
        second.load(episode_id, participant_id, APPLE)
    assert refused.value.code == "unknown_episode"
    assert "another server process holds it" in str(refused.value)


def test_an_interrupted_episode_resumes_within_the_timeout_and_not_after(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    participant_id = add_participant(migrated_engine)

    async def scenario() -> str:
        episode_id, _ = await play_then_die(factory, participant_id, 0.4)
        return episode_id

    episode_id = asyncio.run(scenario())
    assert interrupt_orphaned_episodes(factory, "sweeper") == 1
    assert status_of(migrated_engine, episode_id) == "interrupted"
    late = EpisodeStore(factory, "late", resume_timeout_s=0.001)
    with pytest.raises(protocol.ProtocolError) as refused:
        late.load(episode_id, participant_id, GAMES["apple"])
    assert refused.value.code == "unknown_episode" and "waited" in str(refused.value)
    with pytest.raises(protocol.ProtocolError) as wrong:
        late.load(episode_id, participant_id, GAMES["gopher"])
    assert wrong.value.code == "wrong_game"
    store = EpisodeStore(factory, "in-time", RESUME_TIMEOUT_S)
    assert store.claim(store.load(episode_id, participant_id, APPLE))
    with factory() as session:
        episode = session.get(Episode, episode_id)
        assert episode is not None
        assert (episode.status, episode.server_instance) == (EpisodeStatus.RUNNING, "in-time")
        assert "ended_by" not in episode.flags and episode.ended_at is None


def test_a_process_that_lost_its_episode_writes_neither_its_steps_nor_its_end(
    migrated_engine: Engine,
) -> None:
    factory = make_session_factory(migrated_engine)
    participant_id = add_participant(migrated_engine)

    async def scenario() -> str:
        episode_id, _ = await play_then_die(factory, participant_id, 0.4)
        return episode_id

    episode_id = asyncio.run(scenario())
    store = EpisodeStore(factory, "new-owner", RESUME_TIMEOUT_S)
    history = store.load(episode_id, participant_id, APPLE)
    assert store.claim(history)
    stored = len(history.actions)
    # The old owner was only taken for dead: its late writes must not land.
    zombie = Recorder(factory, "dead-process", flush_interval_s=0.05)
    zombie.start()
    observation = history.last_observation
    zombie.append_step(
        episode_id,
        StepRecord(stored - 1, 0, 0.0, False, False, observation, 0, 0, 1.0, {"keys": []}),
    )
    assert zombie.wait_idle()  # a batch of its own: the steps' primary key refuses it
    zombie.finish_episode(
        EpisodeEnd(episode_id, EpisodeStatus.COMPLETED, 99.0, stored, observation, 2.0, {})
    )
    zombie.stop()
    status, steps, indices = status_and_steps(migrated_engine, episode_id)
    assert (status, steps) == ("running", stored)
    assert indices == list(range(stored))
    with factory() as session:
        episode = session.get(Episode, episode_id)
        assert episode is not None and episode.server_instance == "new-owner"
        assert episode.score != 99.0 and episode.ended_at is None
