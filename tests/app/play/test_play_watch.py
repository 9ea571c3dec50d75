"""The staff watch socket (`/ws/watch/{game}`) and the recorder watchdog, in-process on a fake
socket.

The watch socket: a `watch` or `replay` starts the episode its opener chose (actor and seed),
shown on the socket and recorded nowhere; `start` and `resume` are refused with `bad_state`;
an opener's refusal starts nothing; and when the watcher leaves, the episode ends at once
instead of waiting for a resume.

`PlayHub.watch_recorder`: while the recorder is stalled it tells each player on a socket once
(`recording_stalled`), not staff and not a dropped game; it tells them again only after the
recorder recovered and stalled anew; it ends and pauses no game, checks every `every_s` (one
second by default) and keeps watching until cancelled. Its sleeps are driven by the test (the
hub's `asyncio.sleep` is replaced by one that waits for the test's tick), so no test waits on
the clock.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from app.play import hub as hub_module
from app.play import protocol
from app.play.actors import Actor, BotActor
from app.play.conversation import WatchRequest
from app.play.episode import SessionState
from app.play.hub import Player, PlayHub
from games import GAMES
from tests.app.play.test_play_hub import (
    APPLE,
    PLAYER,
    START,
    FakeSocket,
    episode_id,
    error,
    until,
)
from tests.app.play.test_play_streaming import MemorySink

WATCH = {"type": "watch", "policy": 3, "seed": 5}
BAD_STATE = error("bad_state", "this socket watches: send 'watch' or 'replay' to start an episode")


class Opener:
    """A watch opener: keeps the messages it was given and opens a bot's episode on `seed`."""

    def __init__(self, seed: int | None = 7, refusal: protocol.ProtocolError | None = None):
        self.seed = seed
        self.refusal = refusal
        self.requests: list[WatchRequest] = []

    async def __call__(self, message: WatchRequest) -> tuple[Actor, int | None]:
        self.requests.append(message)
        if self.refusal is not None:
            raise self.refusal
        return BotActor(APPLE, "humanlike", seed=2), self.seed


class SteppedSleep:
    """Stands in for the hub's `asyncio` module: `sleep` records its delay and returns only
    when the test calls `tick`; everything else is asyncio's own."""

    def __init__(self) -> None:
        self.delays: list[Any] = []
        self._ticks: asyncio.Queue[None] = asyncio.Queue()

    def __getattr__(self, name: str) -> Any:
        return getattr(asyncio, name)

    async def sleep(self, delay: Any) -> None:
        self.delays.append(delay)
        await self._ticks.get()

    async def tick(self) -> None:
        """Let the sleeping watchdog wake once, and wait until it sleeps again."""
        asleep = len(self.delays)
        self._ticks.put_nowait(None)
        await until(lambda: len(self.delays) > asleep, "the watchdog to sleep again")


def test_a_watch_plays_the_episode_its_opener_chose_on_the_socket_and_records_nothing() -> None:
    async def scenario() -> tuple[MemorySink, FakeSocket, Opener, PlayHub, dict[str, Any]]:
        sink = MemorySink()
        hub = PlayHub(sink, GAMES)
        opener = Opener(seed=7)
        socket = FakeSocket()
        watched = asyncio.create_task(hub.watch(socket, APPLE, opener))
        socket.send(WATCH)
        await until(lambda: len(socket.frame_headers) == 2, "two frames")
        session = hub.sessions[episode_id(socket)]
        await until(lambda: session.step_index > 3, "some steps")
        seen = {"seed": session.seed, "width": session.width, "height": session.height}
        socket.send({"type": "stop"})
        await until(lambda: bool(socket.of_type("end")), "the end")
        socket.send({"type": "replay", "episode": "e-1"})
        await until(lambda: len(socket.of_type("episode")) == 2, "the replayed episode")
        seen["replay seed"] = hub.sessions[socket.of_type("episode")[1]["episode"]].seed
        socket.drop()
        await watched
        return sink, socket, opener, hub, seen

    sink, socket, opener, hub, seen = asyncio.run(scenario())
    assert opener.requests == [
        protocol.WatchMessage(type="watch", policy=3, seed=5),
        protocol.ReplayMessage(type="replay", episode="e-1"),
    ]
    first = socket.of_type("episode")[0]
    assert first == protocol.episode_message(
        first["episode"], "apple", APPLE.fps, APPLE.duration_s, seen["width"], seen["height"], 0
    )
    # The opener's seed, not the message's: a replay resets the game with its recording's seed.
    assert seen["seed"] == 7 and seen["replay seed"] == 7
    (end,) = socket.of_type("end")
    assert (end["episode"], end["status"]) == (first["episode"], "abandoned")
    assert socket.error_codes() == []
    # Nothing a watch socket shows reaches the hub's recorder.
    assert (sink.starts, sink.steps, sink.events, sink.ends) == ([], [], [], [])
    assert hub.sessions == {}


def test_start_and_resume_on_a_watch_socket_are_refused_as_bad_state_saying_what_to_send() -> None:
    async def scenario() -> tuple[FakeSocket, Opener, PlayHub]:
        hub = PlayHub(MemorySink(), GAMES)
        opener = Opener()
        socket = FakeSocket()
        watched = asyncio.create_task(hub.watch(socket, APPLE, opener))
        socket.send(START)
        socket.send({"type": "resume", "episode": "e-1"})
        await until(lambda: len(socket.texts) == 2, "two answers")
        assert hub.sessions == {}
        socket.drop()
        await watched
        return socket, opener, hub

    socket, opener, hub = asyncio.run(scenario())
    assert socket.texts == [BAD_STATE, BAD_STATE]
    assert opener.requests == [] and socket.frames == 0


def test_a_watch_its_opener_refuses_starts_nothing_and_the_socket_may_watch_again() -> None:
    async def scenario() -> tuple[FakeSocket, PlayHub, int]:
        hub = PlayHub(MemorySink(), GAMES)
        opener = Opener(refusal=protocol.ProtocolError("unknown_policy", "no policy 3"))
        socket = FakeSocket()
        watched = asyncio.create_task(hub.watch(socket, APPLE, opener))
        socket.send(WATCH)
        await until(lambda: bool(socket.texts), "the refusal")
        assert hub.sessions == {}
        opener.refusal = None
        socket.send(WATCH)
        await until(lambda: bool(socket.of_type("episode")), "the episode")
        running = len(hub.sessions)
        socket.drop()
        await watched
        return socket, hub, running

    socket, hub, running = asyncio.run(scenario())
    assert socket.of_type("error") == [error("unknown_policy", "no policy 3")]
    assert running == 1 and hub.sessions == {}


def test_when_the_watcher_leaves_the_watched_episode_ends_at_once_and_waits_for_no_resume() -> None:
    async def scenario() -> tuple[PlayHub, Any, list[str]]:
        hub = PlayHub(MemorySink(), GAMES, resume_timeout_s=30)
        socket = FakeSocket()
        watched = asyncio.create_task(hub.watch(socket, APPLE, Opener()))
        socket.send(WATCH)
        await until(lambda: bool(socket.frame_headers), "a frame")
        session = hub.sessions[episode_id(socket)]
        socket.drop()
        await watched
        # Nobody may take it over either: a staff socket resumes nothing.
        again = FakeSocket()
        resumed = asyncio.create_task(hub.serve(again, APPLE, Player(None, False)))
        again.send({"type": "resume", "episode": session.episode_id})
        await until(lambda: bool(again.texts), "the answer to the resume")
        again.drop()
        await resumed
        return hub, session, again.error_codes()

    hub, session, codes = asyncio.run(scenario())
    assert session.state == SessionState.ENDED
    assert hub.sessions == {} and hub.paused == {} and hub._abandon_timers == {}
    assert codes == ["unknown_episode"]


def stalled_message(reason: str) -> dict[str, str]:
    return error(
        "recording_stalled",
        f"your game cannot be saved right now ({reason}); it is kept and saved when the server "
        "recovers",
    )


def test_a_stalled_recorder_tells_each_player_once_per_stall_and_no_staff_or_dropped_game(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    async def scenario() -> dict[str, Any]:
        sleeper = SteppedSleep()
        monkeypatch.setattr(hub_module, "asyncio", sleeper)
        sink = MemorySink()
        stalled: list[str | None] = [None]
        checks: list[str | None] = []

        def recording_stalled() -> str | None:
            checks.append(stalled[0])
            return stalled[0]

        hub = PlayHub(sink, GAMES, resume_timeout_s=30, recording_stalled=recording_stalled)
        sockets = {name: FakeSocket() for name in ("one", "two", "dropped", "staff")}
        conversations = [
            asyncio.create_task(hub.serve(sockets["one"], APPLE, PLAYER)),
            asyncio.create_task(hub.serve(sockets["two"], APPLE, Player(2, True))),
            asyncio.create_task(hub.serve(sockets["dropped"], APPLE, Player(3, True))),
            asyncio.create_task(hub.watch(sockets["staff"], APPLE, Opener())),
        ]
        for name, socket in sockets.items():
            socket.send(WATCH if name == "staff" else START)
        await until(lambda: all(s.frame_headers for s in sockets.values()), "every game's frame")
        dropped = hub.sessions[episode_id(sockets["dropped"])]
        sockets["dropped"].drop()
        await conversations.pop(2)
        assert list(hub.paused) == [dropped.episode_id]
        playing = [hub.sessions[episode_id(sockets[name])] for name in ("one", "two", "staff")]
        errors: dict[str, Any] = {}

        async def check(stalled_now: str | None) -> None:
            """One wake of the watchdog with the recorder in `stalled_now`; then every error
            the sockets were sent so far."""
            stalled[0] = stalled_now
            await sleeper.tick()
            for session in playing:
                assert session.stream is not None
                await session.stream.flush()
            errors[f"after {len(checks)}"] = {
                name: socket.of_type("error") for name, socket in sockets.items()
            }

        checks.clear()  # the starts asked too: count the watchdog's checks only
        watchdog = asyncio.create_task(hub.watch_recorder(every_s=0.25))
        await until(lambda: bool(sleeper.delays), "the watchdog's first sleep")
        await check("the disk is full")  # stalled by the first check: told at once
        steps_when_told = len(sink.steps)
        await check("the disk is full")  # still stalled: nobody is told twice
        await check(None)  # recovered: nothing to tell
        await check(None)
        await check("the database is read-only")  # stalled anew: told again
        await until(lambda: len(sink.steps) > steps_when_told + 3, "steps after the tell")
        outcome = {
            "errors": errors,
            "checks": checks,
            "delays": list(sleeper.delays),
            "states": [session.state for session in playing],
            "ends": list(sink.ends),
            "paused": list(hub.paused),
            "watching": not watchdog.done(),
        }
        watchdog.cancel()
        with pytest.raises(asyncio.CancelledError):
            await watchdog
        for socket in sockets.values():
            socket.drop()
        await asyncio.gather(*conversations)
        await hub.shutdown()
        return outcome

    outcome = asyncio.run(scenario())
    full = stalled_message("the disk is full")
    read_only = stalled_message("the database is read-only")
    told_once = {"one": [full], "two": [full], "dropped": [], "staff": []}
    assert outcome["errors"] == {
        "after 1": told_once,
        "after 2": told_once,
        "after 3": told_once,
        "after 4": told_once,
        "after 5": {
            "one": [full, read_only],
            "two": [full, read_only],
            "dropped": [],
            "staff": [],
        },
    }
    assert outcome["checks"] == [
        "the disk is full",
        "the disk is full",
        None,
        None,
        "the database is read-only",
    ]
    # Once per `every_s`, and asleep again after the last check: it keeps watching.
    assert outcome["delays"] == [0.25] * 6 and outcome["watching"]
    # Telling is all it does: every game goes on, none ends, the dropped one still waits.
    assert outcome["states"] == [SessionState.RUNNING] * 3
    assert outcome["ends"] == [] and len(outcome["paused"]) == 1


def test_a_player_who_comes_back_during_a_stall_is_told_on_the_new_socket_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A stall's notice belongs to the socket it was sent on: a game that resumes on a new
    socket while the stall lasts (a reload, a dropped connection) is told there, once; one that
    dropped before the stall began is told when it comes back."""

    async def scenario() -> dict[str, list[list[dict[str, Any]]]]:
        sleeper = SteppedSleep()
        monkeypatch.setattr(hub_module, "asyncio", sleeper)
        stalled: list[str | None] = [None]
        hub = PlayHub(
            MemorySink(), GAMES, resume_timeout_s=30, recording_stalled=lambda: stalled[0]
        )
        first = {"early": FakeSocket(), "told": FakeSocket()}
        served = {
            "early": asyncio.create_task(hub.serve(first["early"], APPLE, PLAYER)),
            "told": asyncio.create_task(hub.serve(first["told"], APPLE, Player(2, True))),
        }
        for socket in first.values():
            socket.send(START)
        await until(lambda: all(s.frame_headers for s in first.values()), "both games' frames")
        episodes = {name: episode_id(socket) for name, socket in first.items()}
        first["early"].drop()  # gone before the stall begins
        await served.pop("early")
        watchdog = asyncio.create_task(hub.watch_recorder(every_s=0.25))
        await until(lambda: bool(sleeper.delays), "the watchdog's first sleep")

        async def check() -> None:
            await sleeper.tick()
            for session in hub.sessions.values():
                if session.stream is not None:
                    await session.stream.flush()

        stalled[0] = "the disk is full"
        await check()  # "told" is told; "early" has no socket
        first["told"].drop()
        await served.pop("told")
        again = {"early": FakeSocket(), "told": FakeSocket()}
        players = {"early": PLAYER, "told": Player(2, True)}
        for name, socket in again.items():
            served[name] = asyncio.create_task(hub.serve(socket, APPLE, players[name]))
            socket.send({"type": "resume", "episode": episodes[name]})
        await until(lambda: all(s.frame_headers for s in again.values()), "the resumed frames")
        await check()  # both back on new sockets, still stalled: each told there
        await check()  # and not again
        errors = {
            name: [first[name].of_type("error"), again[name].of_type("error")] for name in first
        }
        watchdog.cancel()
        with pytest.raises(asyncio.CancelledError):
            await watchdog
        for socket in again.values():
            socket.drop()
        await asyncio.gather(*served.values())
        await hub.shutdown()
        return errors

    errors = asyncio.run(scenario())
    full = stalled_message("the disk is full")
    assert errors == {"early": [[], [full]], "told": [[full], [full]]}


def test_the_recorder_watchdog_checks_every_second_by_default_until_it_is_cancelled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    async def scenario() -> tuple[list[Any], int]:
        sleeper = SteppedSleep()
        monkeypatch.setattr(hub_module, "asyncio", sleeper)
        checks: list[float] = []

        def recording_stalled() -> str | None:
            checks.append(asyncio.get_running_loop().time())
            return None

        hub = PlayHub(MemorySink(), GAMES, recording_stalled=recording_stalled)
        watchdog = asyncio.create_task(hub.watch_recorder())
        await until(lambda: bool(sleeper.delays), "the watchdog's first sleep")
        await sleeper.tick()
        await sleeper.tick()
        watchdog.cancel()
        with pytest.raises(asyncio.CancelledError):
            await watchdog
        return sleeper.delays, len(checks)

    delays, checks = asyncio.run(scenario())
    assert delays == [1.0, 1.0, 1.0] and checks == 2
