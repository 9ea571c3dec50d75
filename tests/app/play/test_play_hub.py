"""The hub's conversation in-process, on a fake socket: input ids, the errors of a message at the
wrong time (stale_input, already_playing, bad_state), keys released when the socket drops, what
each play message does, the admission rules (games per participant, the total cap, a stalled
recorder, a paused game replaced), the bounds on paused games and the resume path.

The sessions tick in real time (the hub's sessions use the real clock), so each test plays for
a fraction of a second and waits on what the session records, never on a fixed delay. The
admission and pause-bound tests use sessions the hub created but never started: the rules count
sessions, and an unstarted one does not tick.
"""

from __future__ import annotations

import asyncio
import json
import types
from collections.abc import Callable
from typing import Any

import pytest

from app.models import EpisodeStatus
from app.play import conversation as conversation_module
from app.play import protocol
from app.play.actors import Actor, BotActor, HumanActor
from app.play.conversation import MAX_ERRORS_PER_CONNECTION
from app.play.episode import EpisodeHistory, SessionState
from app.play.frames import FrameStream
from app.play.hub import Player, PlayHub
from app.play.session import PlaySession
from games import GAMES, GameSpec
from tests.app.play.test_play_streaming import MemorySink

APPLE = GAMES["apple"]
GOPHER = GAMES["gopher"]
PLAYER = Player(participant_id=1, consented=True)
WAIT_S = 10.0


class FakeSocket:
    """A WebSocket whose client is the test: `send` queues a client message, `texts` keeps what
    the server sent as text (JSON), `drop()` disconnects."""

    def __init__(self) -> None:
        self.incoming: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self.texts: list[dict[str, Any]] = []
        self.frames = 0
        self.frame_headers: list[tuple[int, int, int, int]] = []
        """(seq, step, input_id, flags) of every frame the server sent."""
        self.closed: tuple[int, str | None] | None = None

    def send(self, message: dict[str, Any]) -> None:
        self.incoming.put_nowait({"type": "websocket.receive", "text": json.dumps(message)})

    def send_binary(self, data: bytes) -> None:
        self.incoming.put_nowait({"type": "websocket.receive", "bytes": data})

    def drop(self) -> None:
        self.incoming.put_nowait({"type": "websocket.disconnect"})

    async def receive(self) -> dict[str, Any]:
        return await self.incoming.get()

    async def send_text(self, data: str) -> None:
        self.texts.append(json.loads(data))

    async def send_bytes(self, data: bytes) -> None:
        self.frames += 1
        self.frame_headers.append(protocol.unpack_header(data))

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


# -- helpers of the admission, dispatch and resume tests ---------------------------------------


def error(code: str, message: str) -> dict[str, str]:
    return {"type": "error", "code": code, "message": message}


START = {"type": "start", "seed": 3}


async def refusal_of(
    hub: PlayHub, player: Player, message: dict[str, Any], spec: GameSpec = APPLE
) -> dict[str, Any]:
    """The error a fresh socket of `player` on `spec`'s game is answered for `message`."""
    socket = FakeSocket()
    served = asyncio.create_task(hub.serve(socket, spec, player))
    socket.send(message)
    await until(lambda: bool(socket.texts), f"the answer to {message['type']}")
    socket.drop()
    await served
    assert socket.of_type("episode") == []
    (answer,) = socket.texts
    return answer


def running_game(
    hub: PlayHub, participant_id: int | None, address: str | None = None
) -> PlaySession:
    """A game of `participant_id` (None: staff) from `address` on a socket; created, never
    started."""
    return hub.create_session(
        APPLE, HumanActor(APPLE), seed=1, participant_id=participant_id, address=address
    )


def paused_game(
    hub: PlayHub, participant_id: int | None, address: str | None = None
) -> PlaySession:
    """A game of `participant_id` from `address` whose socket dropped: it waits for a resume."""
    session = running_game(hub, participant_id, address)
    hub.orphan(session)
    return session


async def refused_admission(
    hub: PlayHub, participant_id: int | None, address: str | None = None
) -> dict[str, str]:
    with pytest.raises(protocol.ProtocolError) as refused:
        await hub.admit(participant_id, address)
    return refused.value.to_message()


def endings(sink: MemorySink) -> list[tuple[str, str, str | None]]:
    """(episode, status, ended_by) of every ended episode, in the order they ended."""
    return [(end.episode_id, str(end.status), end.flags.get("ended_by")) for end in sink.ends]


def test_a_new_game_ends_its_participants_paused_one_then_counts_their_running_games_and_all() -> (
    None
):
    async def scenario() -> MemorySink:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, games_per_participant=1, max_games=3)
        mine_paused = paused_game(hub, 1)
        mine_timer = hub._abandon_timers[mine_paused.episode_id]
        theirs_paused = paused_game(hub, 2)
        running_game(hub, 2)

        await hub.admit(1)  # nothing of participant 1's runs: admitted; their paused game ends
        assert endings(sink) == [(mine_paused.episode_id, "abandoned", "replaced")]
        assert mine_paused.episode_id not in hub.sessions
        assert mine_timer.cancelled() and list(hub.paused) == [theirs_paused.episode_id]

        running_game(hub, 1)
        assert await refused_admission(hub, 1) == error(
            "already_playing",
            "you have 1 game(s) running on another connection; finish or stop it first",
        )
        # Participant 3 has nothing: the others' running and paused games are not theirs, and
        # of the three sessions only the two with a socket count towards the cap of 3.
        assert hub.running_games == 2
        await hub.admit(3)

        staff = running_game(hub, None)
        assert hub.running_games == 3
        busy = error(
            "server_busy", "the server runs as many games as it can (3); try again in a minute"
        )
        assert await refused_admission(hub, 3) == busy
        assert await refused_admission(hub, None) == busy  # staff count and are counted
        await staff.end(EpisodeStatus.ABANDONED, "stop")
        await hub.admit(3)
        await hub.admit(None)
        assert list(hub.paused) == [theirs_paused.episode_id]
        return sink

    sink = asyncio.run(scenario())
    assert [ended_by for _, _, ended_by in endings(sink)] == ["replaced", "stop"]


def test_a_start_needs_consent_its_own_assignment_and_a_working_recorder_and_records_them() -> None:
    lookups: list[tuple[int, str, str]] = []

    async def practice_lookup(participant_id: int, token: str, game: str) -> int:
        lookups.append((participant_id, token, game))
        if token != "A-1":
            raise protocol.ProtocolError("unknown_assignment", "no assignment A-2 of yours")
        return 77

    async def scenario() -> tuple[MemorySink, dict[str, dict[str, Any]], PlayHub]:
        sink = MemorySink()
        stalled: list[str | None] = [None]
        hub = PlayHub(
            sink, GAMES, practice_lookup=practice_lookup, recording_stalled=lambda: stalled[0]
        )
        without_practice = PlayHub(sink, GAMES)
        practice = {"type": "start", "seed": 9, "assignment": "A-1"}
        refusals = {
            "not consented": await refusal_of(hub, Player(1, False), START),
            "no participant": await refusal_of(hub, Player(None, True), START),
            "no practice here": await refusal_of(without_practice, PLAYER, practice),
            "not theirs": await refusal_of(hub, PLAYER, {**practice, "assignment": "A-2"}),
        }
        stalled[0] = "the disk is full"
        refusals["stalled"] = await refusal_of(hub, PLAYER, START)
        assert sink.starts == [] and hub.sessions == {} and without_practice.sessions == {}

        stalled[0] = None
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send(practice)
        await until(lambda: bool(socket.of_type("episode")), "the practice episode")
        assert list(hub.sessions) == [episode_id(socket)]
        socket.send({"type": "stop"})
        await until(lambda: bool(sink.ends), "the end")
        socket.drop()
        await served
        return sink, refusals, hub

    sink, refusals, hub = asyncio.run(scenario())
    consent = error(
        "consent_required",
        "create a participant with consent (POST /api/participants) before playing",
    )
    assert refusals == {
        "not consented": consent,
        "no participant": consent,
        "no practice here": error(
            "unknown_assignment", "this server plays no study practice games"
        ),
        "not theirs": error("unknown_assignment", "no assignment A-2 of yours"),
        "stalled": error(
            "recording_stalled", "games cannot be recorded right now (the disk is full)"
        ),
    }
    assert lookups == [(1, "A-2", "apple"), (1, "A-1", "apple")]
    (start,) = sink.starts
    assert (start.game, start.seed, start.participant_id, start.assignment_id) == (
        "apple",
        9,
        1,
        77,
    )
    assert (start.source, start.policy_id) == ("human", None)
    assert endings(sink) == [(start.episode_id, "abandoned", "stop")]
    assert hub.sessions == {}


def test_each_play_message_acts_on_its_sockets_episode_and_only_while_it_runs() -> None:
    async def scenario() -> tuple[MemorySink, FakeSocket, PlayHub, dict[str, Any]]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, resume_timeout_s=30)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        seen: dict[str, Any] = {}

        def answered(count: int) -> Callable[[], bool]:
            return lambda: len(socket.error_codes()) == count

        # Before any episode: input, stop and visibility have nothing to act on.
        socket.send(input_message(1, ["ArrowUp"]))
        socket.send({"type": "stop"})
        socket.send({"type": "visibility", "hidden": True})
        socket.send({"type": "watch", "policy": 1, "seed": None})
        socket.send({"type": "replay", "episode": "e"})
        await until(answered(5), "five refusals")

        socket.send(START)
        await until(lambda: len(socket.frame_headers) == 2, "two frames in flight")
        session = hub.sessions[episode_id(socket)]
        socket.send({"type": "ack", "seq": socket.frame_headers[1][0]})  # frees the window
        await until(lambda: len(socket.frame_headers) > 2, "a frame after the ack")
        socket.send({"type": "ack", "seq": 10_000})
        socket.send({"type": "input", "id": 1, "keys": ["ArrowUp"], "axes": [0.5], "seen": 1})
        socket.send(input_message(1, ["ArrowUp"]))  # the refused input did not take id 1
        await until(lambda: any(s.input_id == 1 for s in sink.steps), "input 1 to be stepped")
        assert session.actor.input_id == 1 and answered(7)()

        socket.send({"type": "visibility", "hidden": True})
        socket.send({"type": "visibility", "hidden": True})  # already hidden: no second pause
        socket.send({"type": "ack", "seq": 10_000})  # a marker: the two above were handled
        await until(answered(8), "the marker")
        await until(lambda: socket.of_type("hud")[-1]["paused"] is True, "a paused HUD")
        seen["hidden"] = (session.state, set(session.pause_reasons))
        socket.send({"type": "visibility", "hidden": False})
        socket.send({"type": "visibility", "hidden": False})  # already shown: nothing
        socket.send(input_message(2, []))
        await until(lambda: any(s.input_id == 2 for s in sink.steps), "steps once shown")
        await until(lambda: socket.of_type("hud")[-1]["paused"] is False, "a running HUD")
        seen["shown"] = (session.state, set(session.pause_reasons))

        socket.send({"type": "stop"})
        await until(lambda: bool(socket.of_type("end")), "the end")
        # An ended episode is no episode: the same refusals as before the start.
        socket.send(input_message(3, ["ArrowUp"]))
        socket.send({"type": "stop"})
        socket.send({"type": "visibility", "hidden": True})
        await until(answered(11), "the refusals after the end")
        socket.drop()
        await served
        return sink, socket, hub, seen

    sink, socket, hub, seen = asyncio.run(scenario())
    no_episode = error("no_episode", "send 'start' or 'resume' first")
    not_here = "is not a play message; staff watch on /ws/watch/{game}"
    bad_ack = error("bad_ack", "frame 10000 was never sent on this connection")
    errors = socket.of_type("error")
    assert errors[:6] == [
        no_episode,
        no_episode,
        no_episode,
        error("unknown_type", f"'watch' {not_here}"),
        error("unknown_type", f"'replay' {not_here}"),
        bad_ack,
    ]
    assert errors[6]["code"] == "bad_message"
    assert errors[6]["message"].startswith("input refused: axes must hold at least two values")
    assert errors[7:] == [bad_ack, no_episode, no_episode, no_episode]

    assert seen["hidden"] == (SessionState.PAUSED, {"hidden"})
    assert seen["shown"] == (SessionState.RUNNING, set())
    events = [(kind, detail) for kind, _, detail in sink.events]
    assert events == [("pause", {"reason": "hidden"}), ("resume", {"reason": "hidden"})]
    (_, paused_at, _), (_, resumed_at, _) = sink.events
    assert paused_at == resumed_at  # no step was taken while the tab was hidden

    (end,) = sink.ends
    assert socket.of_type("end") == [
        protocol.end_message(end.episode_id, end.score, end.steps, "abandoned")
    ]
    assert end.flags == {"ended_by": "stop"} and end.steps == len(sink.steps)
    # The socket dropped after its episode ended: nothing waits for a resume.
    assert hub.sessions == {} and hub.paused == {} and hub._abandon_timers == {}


def test_a_binary_message_is_refused_and_a_flood_closes_the_socket_and_leaves_its_game_paused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Every message arrives in the same instant, so the 201st is one too many.
    monkeypatch.setattr(conversation_module, "time", types.SimpleNamespace(monotonic=lambda: 100.0))
    limit = protocol.MAX_MESSAGES_PER_SECOND

    async def scenario() -> tuple[MemorySink, FakeSocket, PlayHub, PlaySession]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, resume_timeout_s=30)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send_binary(b"")  # even an empty binary message is no text
        socket.send(START)
        await until(lambda: bool(socket.of_type("episode")), "the episode")
        for input_id in range(1, limit):  # messages 3 to 201
            socket.send(input_message(input_id, []))
        socket.send(input_message(limit, []))  # never read: the socket is closed by then
        await asyncio.wait_for(served, WAIT_S)
        (session,) = hub.sessions.values()
        await hub.shutdown()
        return sink, socket, hub, session

    sink, socket, hub, session = asyncio.run(scenario())
    assert socket.of_type("error") == [
        error("binary_not_allowed", "client messages are JSON text, not binary"),
        error("rate_limited", f"more than {limit} messages a second"),
    ]
    assert socket.closed == (1008, "rate_limited")
    assert session.actor.input_id == limit - 2  # the 200th message's input, not the 201st's
    # The closed socket's game waited for a resume, as after any drop, until the shutdown.
    kinds = [kind for kind, _, _ in sink.events]
    assert kinds == ["disconnect", "pause"]
    assert endings(sink) == [(session.episode_id, "interrupted", "shutdown")]


def test_a_dropped_game_waits_for_its_participant_on_its_own_game_and_resumes_at_its_step() -> None:
    async def scenario() -> dict[str, Any]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, resume_timeout_s=30)
        loop = asyncio.get_running_loop()
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send(START)
        await until(lambda: len(sink.steps) > 3, "some steps")
        episode = episode_id(socket)
        session = hub.sessions[episode]
        dropped_from = loop.time()
        socket.drop()
        await served
        dropped_by = loop.time()
        timer = hub._abandon_timers[episode]
        at = session.step_index
        assert list(hub.paused) == [episode] and session.stream is None
        assert session.state == SessionState.PAUSED and session.pause_reasons == {"disconnect"}
        assert dropped_from + 30 <= timer.when() <= dropped_by + 30
        assert sink.events == [("disconnect", at, {}), ("pause", at, {"reason": "disconnect"})]

        refusals = {
            "another game": await refusal_of(
                hub, PLAYER, {"type": "resume", "episode": episode}, GOPHER
            ),
            "no participant": await refusal_of(
                hub, Player(None, False), {"type": "resume", "episode": episode}
            ),
            "a stranger": await refusal_of(
                hub, Player(2, True), {"type": "resume", "episode": episode}
            ),
        }
        stream = FrameStream(FakeSocket())
        with pytest.raises(protocol.ProtocolError) as unknown:
            hub.adopt("x" * 100, PLAYER, stream, APPLE)
        # A socket without a participant resumes nothing, not even a game without one.
        unattended = PlayHub(MemorySink(), GAMES)
        anonymous = running_game(unattended, None)
        anonymous.start()
        unattended.orphan(anonymous)
        with pytest.raises(protocol.ProtocolError) as nobodys:
            unattended.adopt(anonymous.episode_id, Player(None, False), stream, APPLE)
        assert nobodys.value.code == "unknown_episode" and anonymous.stream is None
        await unattended.shutdown()
        await stream.close()
        # Refused, the game goes on waiting, its timer running, for its own socket.
        assert list(hub.paused) == [episode] and hub._abandon_timers[episode] is timer
        assert not timer.cancelled() and session.stream is None and len(sink.events) == 2

        again = FakeSocket()
        resumed = asyncio.create_task(hub.serve(again, APPLE, PLAYER))
        again.send({"type": "resume", "episode": episode})
        await until(lambda: bool(again.frame_headers), "the resumed frame")
        assert timer.cancelled() and hub._abandon_timers == {} and hub.paused == {}
        assert session.state == SessionState.RUNNING and session.pause_reasons == set()
        # While it has a socket, nobody else takes it over, not even its own participant.
        taken = await refusal_of(hub, PLAYER, {"type": "resume", "episode": episode})
        await until(lambda: len(sink.steps) > at + 3, "steps after the resume")
        again.send({"type": "stop"})
        await until(lambda: bool(sink.ends), "the end")
        again.drop()
        await resumed
        return {
            "episode": episode,
            "session": session,
            "at": at,
            "refusals": refusals,
            "unknown": unknown.value.to_message(),
            "taken": taken,
            "again": again,
            "sink": sink,
        }

    outcome = asyncio.run(scenario())
    episode, session, at = outcome["episode"], outcome["session"], outcome["at"]
    sink, again = outcome["sink"], outcome["again"]
    not_yours = error(
        "unknown_episode", f"no episode {episode!r} of yours is waiting to be resumed"
    )
    assert outcome["refusals"] == {
        "another game": error(
            "wrong_game",
            f"episode {episode!r} is a game of apple, not of gopher: resume it on /ws/play/apple",
        ),
        "no participant": not_yours,
        "a stranger": not_yours,
    }
    assert outcome["unknown"] == error(
        "unknown_episode", f"no episode {'x' * 64!r} of yours is waiting to be resumed"
    )
    assert outcome["taken"] == not_yours
    assert again.of_type("episode")[0] == protocol.episode_message(
        episode, "apple", APPLE.fps, APPLE.duration_s, session.width, session.height, at
    )
    seq, step, _, flags = again.frame_headers[0]
    assert (step, flags) == (at, protocol.FLAG_RESUMED) and seq > 0
    assert sink.events[2:] == [("reconnect", at, {}), ("resume", at, {"reason": "disconnect"})]
    assert [step.index for step in sink.steps] == list(range(len(sink.steps)))
    assert endings(sink) == [(episode, "abandoned", "stop")]


class RefusingStore:
    """A history store that holds no episode this hub could rebuild, and says which it was asked."""

    def __init__(self) -> None:
        self.loads: list[tuple[str, int, str]] = []

    def load(self, episode_id: str, participant_id: int, spec: GameSpec) -> EpisodeHistory:
        self.loads.append((episode_id, participant_id, spec.name))
        raise protocol.ProtocolError("unknown_episode", "another server process holds it")

    def claim(self, history: EpisodeHistory) -> bool:
        raise AssertionError("nothing was loaded, so nothing is claimed")


def test_a_resume_asks_the_history_store_only_for_episodes_this_process_does_not_hold() -> None:
    async def scenario() -> tuple[RefusingStore, dict[str, dict[str, Any]], FakeSocket]:
        store = RefusingStore()
        hub = PlayHub(MemorySink(), GAMES, resume_timeout_s=30, max_games=1, history_store=store)
        socket = FakeSocket()
        served = asyncio.create_task(hub.serve(socket, APPLE, PLAYER))
        socket.send(START)
        await until(lambda: bool(socket.frame_headers), "a frame")
        socket.drop()
        await served
        again = FakeSocket()
        resumed = asyncio.create_task(hub.serve(again, APPLE, PLAYER))
        again.send({"type": "resume", "episode": episode_id(socket)})
        await until(lambda: bool(again.of_type("episode")), "the resumed episode")
        other = Player(3, True)
        elsewhere = {"type": "resume", "episode": "elsewhere"}
        refusals = {"full": await refusal_of(hub, other, elsewhere)}
        again.send({"type": "stop"})
        await until(lambda: bool(again.of_type("end")), "the end")
        refusals["no participant"] = await refusal_of(hub, Player(None, False), elsewhere)
        refusals["not here"] = await refusal_of(hub, other, elsewhere)
        again.drop()
        await resumed
        return store, refusals, again

    store, refusals, again = asyncio.run(scenario())
    assert again.error_codes() == []  # resumed here, without the store
    assert refusals == {
        "full": error(
            "server_busy", "the server runs as many games as it can (1); try again in a minute"
        ),
        "no participant": error(
            "unknown_episode", "no episode 'elsewhere' of yours is waiting to be resumed"
        ),
        "not here": error("unknown_episode", "another server process holds it"),
    }
    assert store.loads == [("elsewhere", 3, "apple")]


def test_a_participant_keeps_one_paused_game_and_beyond_max_paused_the_longest_waiting_ends() -> (
    None
):
    async def scenario() -> tuple[MemorySink, PlayHub, list[PlaySession], dict[str, Any]]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, max_paused=2)
        first = paused_game(hub, 1)
        theirs = paused_game(hub, 2)
        timers = dict(hub._abandon_timers)
        second = paused_game(hub, 1)  # participant 1's second drop: their first game ends
        assert list(hub.paused) == [theirs.episode_id, second.episode_id]
        third = paused_game(hub, 3)  # a third waiting game: participant 2's waited longest
        await until(lambda: len(sink.ends) == 2, "two abandoned games")
        return sink, hub, [first, theirs, second, third], timers

    sink, hub, (first, theirs, second, third), timers = asyncio.run(scenario())
    assert endings(sink) == [
        (first.episode_id, "abandoned", "replaced"),
        (theirs.episode_id, "abandoned", "evicted"),
    ]
    kept = [second.episode_id, third.episode_id]
    assert list(hub.paused) == kept and list(hub.sessions) == kept
    assert list(hub._abandon_timers) == kept
    assert timers[first.episode_id].cancelled() and timers[theirs.episode_id].cancelled()
    assert not any(hub._abandon_timers[episode].cancelled() for episode in kept)


def test_one_address_runs_at_most_games_per_address_whoever_its_participants_are() -> None:
    async def scenario() -> None:
        hub = PlayHub(MemorySink(), GAMES, max_games=10, games_per_address=2)
        running_game(hub, 1, "10.0.0.1")
        running_game(hub, 2, "10.0.0.1")
        paused_game(hub, 3, "10.0.0.1")  # a paused game does not run
        assert await refused_admission(hub, 4, "10.0.0.1") == error(
            "server_busy",
            "10.0.0.1 runs as many games at once as one address may (2); try again when one "
            "of them has ended",
        )
        await hub.admit(4, "10.0.0.2")  # another address
        await hub.admit(None, "10.0.0.1")  # staff are not counted by address

    asyncio.run(scenario())


def test_an_address_keeps_paused_per_address_games_and_its_own_wait_evicted_first() -> None:
    async def scenario() -> tuple[MemorySink, PlayHub, dict[str, PlaySession]]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES, max_paused=4, paused_per_address=2)
        games = {"b1": paused_game(hub, 1, "b"), "a1": paused_game(hub, 2, "a")}
        games["a2"] = paused_game(hub, 3, "a")
        games["a3"] = paused_game(hub, 4, "a")  # a's third: a's longest waiting ends
        await until(lambda: len(sink.ends) == 1, "a's first paused game evicted")
        games["b2"] = paused_game(hub, 5, "b")
        games["c1"] = paused_game(hub, 6, "c")  # five waiting: c has no other, b1 waited longest
        await until(lambda: len(sink.ends) == 2, "the longest waiting evicted")
        games["c2"] = paused_game(hub, 7, "c")  # five again: c's own waits, and ends first
        await until(lambda: len(sink.ends) == 3, "c's own paused game evicted")
        return sink, hub, games

    sink, hub, games = asyncio.run(scenario())
    assert endings(sink) == [
        (games[name].episode_id, "abandoned", "evicted") for name in ("a1", "b1", "c1")
    ]
    assert list(hub.paused) == [games[name].episode_id for name in ("a2", "a3", "b2", "c2")]


def test_a_shutdown_interrupts_running_and_paused_games_and_stops_their_timers() -> None:
    async def scenario() -> tuple[MemorySink, PlayHub, list[str], asyncio.TimerHandle]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES)
        running = running_game(hub, 1)
        paused = paused_game(hub, 2)
        timer = hub._abandon_timers[paused.episode_id]
        await hub.shutdown()
        return sink, hub, [running.episode_id, paused.episode_id], timer

    sink, hub, episodes, timer = asyncio.run(scenario())
    assert sorted(endings(sink)) == sorted(
        (episode, "interrupted", "shutdown") for episode in episodes
    )
    assert timer.cancelled()
    assert hub.sessions == {} and hub.paused == {} and hub._abandon_timers == {}
