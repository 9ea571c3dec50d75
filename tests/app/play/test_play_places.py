"""The per-address game caps across web processes (`app.play.places`, `PlayHub(places=...)`):
two hubs on one database, as two web processes hold them, count one address's running games
together, a dead process's games stop counting, the paused games of an address are bounded over
both (the process that cannot end the other's ends its own), and concurrent takes from many
connections allow exactly the cap."""

from __future__ import annotations

import asyncio
import threading
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import Engine, func, select, update

from app.db import make_engine, make_session_factory
from app.models import EpisodeStatus, GamePlace, ServerInstance
from app.play import protocol
from app.play.actors import HumanActor
from app.play.hub import PlayHub
from app.play.places import SharedPlaces, new_place
from app.play.session import PlaySession
from games import GAMES
from tests.app.play.test_play_hub import endings, until
from tests.app.play.test_play_streaming import MemorySink

APPLE = GAMES["apple"]
ADDRESS = "198.51.100.4"


def register(engine: Engine, *instance_ids: str) -> None:
    now = datetime.now(UTC)
    with make_session_factory(engine)() as session, session.begin():
        for instance_id in instance_ids:
            session.add(ServerInstance(id=instance_id, host="elsewhere", pid=1, heartbeat_at=now))


def hub_of(engine: Engine, instance_id: str, sink: MemorySink, **caps: int) -> PlayHub:
    places = SharedPlaces(make_session_factory(engine), instance_id)
    return PlayHub(sink, GAMES, places=places, max_games=20, **caps)


async def start(hub: PlayHub, participant_id: int, address: str = ADDRESS) -> PlaySession:
    """A participant's game admitted and created as a `start` makes it (never ticking)."""
    place = await hub.admit(participant_id, address)
    return hub.create_session(
        APPLE,
        HumanActor(APPLE),
        seed=1,
        participant_id=participant_id,
        address=address,
        place=place,
    )


async def refused(hub: PlayHub, participant_id: int, address: str = ADDRESS) -> str:
    with pytest.raises(protocol.ProtocolError) as refusal:
        await hub.admit(participant_id, address)
    return refusal.value.code


async def settled(*hubs: PlayHub) -> None:
    """Until every place update the hubs queued has been written."""
    for hub in hubs:
        await hub._on_place_writer(lambda: None)


def stored_places(engine: Engine) -> list[tuple[str, float | None]]:
    with engine.connect() as connection:
        return [
            (row.server_instance, row.paused_at)
            for row in connection.execute(select(GamePlace).order_by(GamePlace.server_instance))
        ]


def test_two_processes_count_one_address_s_running_games_together(
    migrated_engine: Engine,
) -> None:
    register(migrated_engine, "a", "b")

    async def scenario() -> None:
        a = hub_of(migrated_engine, "a", MemorySink(), games_per_address=2)
        b = hub_of(migrated_engine, "b", MemorySink(), games_per_address=2)
        first = await start(a, 1)
        await start(b, 2)
        assert await refused(b, 3) == "server_busy"  # one here, one there: the cap is 2
        assert await refused(a, 3) == "server_busy"
        await start(a, 3, "198.51.100.5")  # another address
        assert [instance for instance, _ in stored_places(migrated_engine)] == ["a", "a", "b"]
        await first.end(EpisodeStatus.ABANDONED, "stop")
        await settled(a)
        await start(b, 3)  # the ended game's place is free
        await a.shutdown()
        await b.shutdown()

    asyncio.run(scenario())
    assert stored_places(migrated_engine) == []  # every game ended: every place released


def test_a_dead_process_s_games_stop_counting(migrated_engine: Engine) -> None:
    register(migrated_engine, "a", "b")

    async def scenario() -> None:
        a = hub_of(migrated_engine, "a", MemorySink(), games_per_address=1)
        b = hub_of(migrated_engine, "b", MemorySink(), games_per_address=1)
        await start(b, 1)
        assert await refused(a, 2) == "server_busy"
        with make_session_factory(migrated_engine)() as session, session.begin():
            session.execute(
                update(ServerInstance)
                .where(ServerInstance.id == "b")
                .values(heartbeat_at=datetime.now(UTC) - timedelta(seconds=60))
            )
        await start(a, 2)  # b's heartbeat is stale: its game no longer counts
        await a.shutdown()

    asyncio.run(scenario())
    with make_session_factory(migrated_engine)() as session, session.begin():
        session.execute(select(ServerInstance).where(ServerInstance.id == "b")).scalar_one()
        session.delete(session.get_one(ServerInstance, "b"))  # the sweep removes the dead one
    assert stored_places(migrated_engine) == []  # and its places go with it


def test_an_address_s_paused_games_are_bounded_over_both_processes(
    migrated_engine: Engine,
) -> None:
    register(migrated_engine, "a", "b")
    sink_a, sink_b = MemorySink(), MemorySink()

    async def scenario() -> tuple[PlaySession, PlaySession, PlaySession]:
        a = hub_of(migrated_engine, "a", sink_a, paused_per_address=1, games_per_address=5)
        b = hub_of(migrated_engine, "b", sink_b, paused_per_address=1, games_per_address=5)
        waiting = await start(a, 1)
        a.orphan(waiting)
        await settled(a)
        assert [paused is not None for _, paused in stored_places(migrated_engine)] == [True]
        dropped = await start(b, 2)
        other = await start(b, 3, "198.51.100.5")
        b.orphan(dropped)  # the address waits on a already: b ends its own
        b.orphan(other)  # another address: kept
        await until(lambda: len(sink_b.ends) == 1, "b's paused game evicted")
        await settled(a, b)
        assert len(stored_places(migrated_engine)) == 2  # a's paused game and b's other one
        return waiting, dropped, other

    waiting, dropped, other = asyncio.run(scenario())
    assert endings(sink_b) == [(dropped.episode_id, "abandoned", "evicted")]
    assert sink_a.ends == []


def test_a_resumed_game_runs_again_in_the_count(migrated_engine: Engine) -> None:
    register(migrated_engine, "a", "b")

    async def scenario() -> None:
        a = hub_of(migrated_engine, "a", MemorySink(), games_per_address=1)
        b = hub_of(migrated_engine, "b", MemorySink(), games_per_address=1)
        game = await start(a, 1)
        a.orphan(game)
        await settled(a)
        await start(b, 2)  # a paused game does not run
        assert await refused(a, 3) == "server_busy"
        await a._on_place_writer(a.places.resume, a._place_of[game.episode_id])  # type: ignore[union-attr]
        assert [paused for _, paused in stored_places(migrated_engine)] == [None, None]
        await a.shutdown()
        await b.shutdown()

    asyncio.run(scenario())


def test_concurrent_takes_from_many_connections_allow_exactly_the_cap(
    migrated_engine: Engine,
) -> None:
    instances = [f"process-{n}" for n in range(10)]
    register(migrated_engine, *instances)
    url = migrated_engine.url.render_as_string(hide_password=False)
    engines = [make_engine(url) for _ in instances]
    places = [
        SharedPlaces(make_session_factory(engine), instance)
        for engine, instance in zip(engines, instances, strict=True)
    ]
    barrier = threading.Barrier(len(places))
    taken: list[bool] = []
    guard = threading.Lock()

    def take(shared: SharedPlaces) -> None:
        shared.paused_elsewhere("warm-up")  # the connection opens before the barrier
        barrier.wait()
        outcome = shared.take(new_place(), ADDRESS, 4)
        with guard:
            taken.append(outcome)

    try:
        threads = [threading.Thread(target=take, args=(shared,)) for shared in places]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=60)
        assert sorted(taken) == [False] * 6 + [True] * 4
        with migrated_engine.connect() as connection:
            assert connection.scalar(select(func.count()).select_from(GamePlace)) == 4
    finally:
        for engine in engines:
            engine.dispose()
