"""The hub's conversation in-process, on a fake socket: input ids, the errors of a message at the
wrong time (stale_input, already_playing, bad_state), and keys released when the socket drops.

The sessions tick in real time (the hub's sessions use the real clock), so each test plays for
a fraction of a second and waits on what the session records, never on a fixed delay.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any

import pytest

from app.play.actors import Actor, BotActor
from app.play.hub import MAX_ERRORS_PER_CONNECTION, Player, PlayHub
from games import GAMES
from tests.test_play_streaming import MemorySink

APPLE = GAMES["apple"]
PLAYER = Player(participant_id=1, consented=True)
WAIT_S = 10.0


class FakeSocket:
    """A WebSocket whose client is the test: `send` queues a client message, `texts` keeps what
    the server sent as text (JSON), `drop()` disconnects."""

    def __init__(self) -> None:
        self.incoming: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self.texts: list[dict[str, Any]] = []
        self.frames = 0
        self.closed: tuple[int, str | None] | None = None

    def send(self, message: dict[str, Any]) -> None:
        self.incoming.put_nowait({"type": "websocket.receive", "text": json.dumps(message)})

    def drop(self) -> None:
        self.incoming.put_nowait({"type": "websocket.disconnect"})

    async def receive(self) -> dict[str, Any]:
        return await self.incoming.get()

    async def send_text(self, data: str) -> None:
        self.texts.append(json.loads(data))

    async def send_bytes(self, data: bytes) -> None:
        self.frames += 1

    async def close(self, code: int = 1000, reason: str | None = None) -> None:
        self.closed = (code, reason)

    def of_type(self, kind: str) -> list[dict[str, Any]]:
        return [text for text in self.texts if text.get("type") == kind]

    def error_codes(self) -> list[str]:
        return [text["code"] for text in self.of_type("error")]


async def until(condition: Callable[[], bool], what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + WAIT_S
    while not condition():
        if loop.time() > deadline:
            pytest.fail(f"gave up after {WAIT_S} s waiting for {what}")
        await asyncio.sleep(0.005)


def input_message(input_id: int, keys: list[str]) -> dict[str, Any]:
    return {"type": "input", "id": input_id, "keys": keys, "axes": None, "seen": 0}


def episode_id(socket: FakeSocket) -> str:
    return str(socket.of_type("episode")[0]["episode"])


def test_an_input_id_that_does_not_increase_is_refused_as_stale() -> None:
    async def scenario() -> tuple[MemorySink, FakeSocket, int]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send({"type": "start", "seed": 3})
        await until(lambda: bool(socket.of_type("episode")), "the episode")
        socket.send(input_message(5, ["ArrowRight"]))
        await until(lambda: any(s.input_id == 5 for s in sink.steps), "input 5 to be stepped")
        socket.send(input_message(5, ["ArrowDown"]))  # the same id again
        socket.send(input_message(4, ["ArrowLeft"]))  # an older one
        await until(lambda: len(socket.error_codes()) == 2, "two errors")
        refused_at = len(sink.steps)
        socket.send(input_message(6, ["ArrowUp"]))
        await until(lambda: any(s.input_id == 6 for s in sink.steps), "input 6 to be stepped")
        socket.send({"type": "stop"})
        await until(lambda: bool(sink.ends), "the end")
        socket.drop()
        await served
        return sink, socket, refused_at

    sink, socket, refused_at = asyncio.run(scenario())
    assert socket.error_codes() == ["stale_input", "stale_input"]
    assert "input id 5 is not above the last one (5)" in socket.of_type("error")[0]["message"]
    assert "input id 4 is not above the last one (5)" in socket.of_type("error")[1]["message"]
    # The refused inputs never drove the game: every step holds input 5's or input 6's keys.
    held = {(step.input_id, tuple(step.info["keys"])) for step in sink.steps[refused_at:]}
    assert held <= {(5, ("ArrowRight",)), (6, ("ArrowUp",))}
    assert all(step.input_id in (0, 5, 6) for step in sink.steps)
    assert [step.input_id for step in sink.steps] == sorted(step.input_id for step in sink.steps)


def test_a_second_start_while_playing_is_refused_as_already_playing() -> None:
    async def scenario() -> tuple[MemorySink, FakeSocket]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send({"type": "start", "seed": 3})
        await until(lambda: bool(socket.of_type("episode")), "the episode")
        socket.send({"type": "start", "seed": 4})
        socket.send({"type": "resume", "episode": episode_id(socket)})
        await until(lambda: len(socket.error_codes()) == 2, "two errors")
        assert len(hub.sessions) == 1
        socket.send({"type": "stop"})
        await until(lambda: bool(sink.ends), "the end")
        # Once the episode has ended, a new one may start on the same socket.
        socket.send({"type": "start", "seed": 4})
        await until(lambda: len(socket.of_type("episode")) == 2, "the second episode")
        socket.send({"type": "stop"})
        await until(lambda: len(sink.ends) == 2, "the second end")
        socket.drop()
        await served
        return sink, socket

    sink, socket = asyncio.run(scenario())
    assert socket.error_codes() == ["already_playing", "already_playing"]
    assert [start.seed for start in sink.starts] == [3, 4]
    assert [end.status for end in sink.ends] == ["abandoned", "abandoned"]


def test_a_watch_socket_refuses_start_and_input_as_bad_state() -> None:
    async def opener(message: Any) -> tuple[Actor, int | None]:
        return BotActor(APPLE, "humanlike", seed=2), 2

    async def scenario() -> FakeSocket:
        hub = PlayHub(MemorySink(), GAMES)
        socket = FakeSocket()
        watched = asyncio.create_task(hub.watch(socket, APPLE, opener))
        socket.send({"type": "start", "seed": 1})
        socket.send({"type": "resume", "episode": "e"})
        await until(lambda: len(socket.error_codes()) == 2, "two errors")
        socket.send({"type": "watch", "policy": 1, "seed": None})
        await until(lambda: bool(socket.of_type("episode")), "the watched episode")
        socket.send(input_message(1, ["ArrowRight"]))
        await until(lambda: len(socket.error_codes()) == 3, "the third error")
        (session,) = hub.sessions.values()
        assert session.actor.input_id == 0 and session.state.value == "running"
        socket.drop()
        await watched
        return socket

    socket = asyncio.run(scenario())
    assert socket.error_codes() == ["bad_state", "bad_state", "bad_state"]
    assert "takes no input" in socket.of_type("error")[2]["message"]


def test_keys_held_when_the_socket_drops_are_released() -> None:
    async def scenario() -> tuple[MemorySink, int, frozenset[str]]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, resume_timeout_s=30)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send({"type": "start", "seed": 3})
        await until(lambda: bool(socket.of_type("episode")), "the episode")
        socket.send(input_message(1, ["ArrowRight", "ArrowDown"]))
        await until(lambda: any(s.input_id == 1 for s in sink.steps), "the held keys to be stepped")
        socket.drop()
        await served
        (session,) = hub.sessions.values()
        held_after_drop = session.actor.keys  # type: ignore[attr-defined]
        dropped_at = len(sink.steps)

        again = FakeSocket()
        resumed = asyncio.create_task(hub.serve(again, APPLE, PLAYER))
        again.send({"type": "resume", "episode": session.episode_id})
        await until(lambda: len(sink.steps) > dropped_at + 5, "steps after the resume")
        again.send({"type": "stop"})
        await until(lambda: bool(sink.ends), "the end")
        again.drop()
        await resumed
        return sink, dropped_at, held_after_drop

    sink, dropped_at, held_after_drop = asyncio.run(scenario())
    assert held_after_drop == frozenset()
    assert sink.steps[dropped_at - 1].info["keys"] == ["ArrowDown", "ArrowRight"]
    # Nobody held a key while the socket was gone, so the resumed game plays no held keys.
    after = sink.steps[dropped_at:]
    assert after and all(step.info["keys"] == [] for step in after)
    assert all(step.action == 4 for step in after)  # Apple's no-op
    kinds = [kind for kind, _, _ in sink.events]
    assert kinds[:3] == ["disconnect", "pause", "reconnect"]


def test_only_its_participant_resumes_a_dropped_episode_and_a_resume_stops_the_abandon_timer() -> (
    None
):
    async def scenario() -> tuple[MemorySink, FakeSocket, FakeSocket, PlayHub]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, resume_timeout_s=0.3)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send({"type": "start", "seed": 3})
        await until(lambda: len(sink.steps) > 3, "some steps")
        episode = episode_id(socket)
        socket.drop()
        await served

        stranger = FakeSocket()
        other = Player(participant_id=2, consented=True)
        refused = asyncio.create_task(hub.serve(stranger, APPLE, other))
        stranger.send({"type": "resume", "episode": episode})
        await until(lambda: bool(stranger.error_codes()), "the stranger's refusal")
        stranger.drop()
        await refused

        again = FakeSocket()
        resumed = asyncio.create_task(hub.serve(again, APPLE, PLAYER))
        again.send({"type": "resume", "episode": episode})
        await until(lambda: bool(again.of_type("episode")), "the resumed episode")
        await asyncio.sleep(0.6)  # twice the resume timeout: the resumed episode must go on
        assert not sink.ends and episode in hub.sessions
        again.send({"type": "stop"})
        await until(lambda: bool(sink.ends), "the end")
        again.drop()
        await resumed
        return sink, stranger, again, hub

    sink, stranger, again, hub = asyncio.run(scenario())
    assert stranger.error_codes() == ["unknown_episode"]
    assert again.error_codes() == []
    assert [(end.status, end.flags["ended_by"]) for end in sink.ends] == [("abandoned", "stop")]
    assert hub.sessions == {}


def test_an_episode_nobody_resumes_in_time_ends_abandoned_and_is_forgotten() -> None:
    async def scenario() -> tuple[MemorySink, PlayHub, FakeSocket, str]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, resume_timeout_s=0.2)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send({"type": "start", "seed": 3})
        await until(lambda: len(sink.steps) > 3, "some steps")
        episode = episode_id(socket)
        socket.drop()
        await served
        await until(lambda: bool(sink.ends), "the abandonment")
        late = FakeSocket()
        refused = asyncio.create_task(hub.serve(late, APPLE, PLAYER))
        late.send({"type": "resume", "episode": episode})
        await until(lambda: bool(late.error_codes()), "the late refusal")
        late.drop()
        await refused
        return sink, hub, late, episode

    sink, hub, late, episode = asyncio.run(scenario())
    (end,) = sink.ends
    assert (end.episode_id, end.status, end.flags["ended_by"]) == (
        episode,
        "abandoned",
        "disconnect",
    )
    assert end.steps == len(sink.steps)
    assert hub.sessions == {}
    assert late.error_codes() == ["unknown_episode"]


def test_the_fifty_first_bad_message_closes_the_socket() -> None:
    async def scenario() -> FakeSocket:
        hub = PlayHub(MemorySink(), GAMES)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        for _ in range(MAX_ERRORS_PER_CONNECTION + 1):
            socket.send({"type": "ack", "seq": 99})
        await asyncio.wait_for(served, WAIT_S)
        return socket

    socket = asyncio.run(scenario())
    codes = socket.error_codes()
    assert codes == ["bad_ack"] * MAX_ERRORS_PER_CONNECTION + ["too_many_errors"]
    assert socket.closed == (1008, "too_many_errors")


def test_a_tab_hidden_when_its_socket_dropped_plays_again_once_resumed() -> None:
    async def scenario() -> tuple[MemorySink, int, int]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, resume_timeout_s=30)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send({"type": "start", "seed": 3})
        await until(lambda: len(sink.steps) > 3, "some steps")
        socket.send({"type": "visibility", "hidden": True})
        await until(lambda: any(kind == "pause" for kind, _, _ in sink.events), "the pause")
        hidden_at = len(sink.steps)
        socket.drop()
        await served
        again = FakeSocket()
        resumed = asyncio.create_task(hub.serve(again, APPLE, PLAYER))
        again.send({"type": "resume", "episode": episode_id(socket)})
        # A fresh page starts visible: the game goes on without a `visibility` message.
        await until(lambda: len(sink.steps) > hidden_at + 5, "steps after the resume")
        again.send({"type": "stop"})
        await until(lambda: bool(sink.ends), "the end")
        again.drop()
        await resumed
        return sink, hidden_at, len(sink.steps)

    sink, hidden_at, steps = asyncio.run(scenario())
    assert steps > hidden_at + 5
    reasons = [(kind, detail.get("reason")) for kind, _, detail in sink.events]
    assert ("resume", "hidden") in reasons and ("resume", "disconnect") in reasons
