"""The hub: every live session of one server process.

`PlayHub` keeps the live sessions and, for `resume_timeout_s`, the paused sessions of dropped
sockets for their participant to `resume`; after that they end as `abandoned`. It bounds them
(`admit`, `orphan`): one paused game per participant (a new `start` ends it, `ended_by`
`replaced`), at most `paused_per_address` paused games of one client address and `max_paused`
in all (beyond either, a paused game ends, `evicted`: the longest waiting of the same address
if it has another, else the longest waiting of all, so one address's churn ends its own games
first), `games_per_participant` running games per participant (`already_playing`),
`games_per_address` running games of one client address and `max_games` in all (both
`server_busy`), so that one address holds neither every game nor every paused place; while the
recorder is stalled (`recording_stalled`, a reason or None) participants' new games are refused
with `recording_stalled`. The address caps count participants' games only (staff's are not);
with `places` (several web processes on one PostgreSQL database) they count the address's games
on every live process (`app.play.places`), the other caps stay this process's own.
`PlayHub.serve` holds one socket's conversation (`app.play.conversation.Conversation`): it
parses each client message (`app.play.protocol`), rate-limits, dispatches, and answers errors
with the protocol's codes.
With a `history_store` (several web processes on one database), a `resume` of an episode this
process does not hold rebuilds it, when its own process died, by replaying its stored actions
(`PlayHub.rebuild`, `app.play.rebuild`).

`PlayHub.watch` holds a staff socket's conversation (`WatchConversation`, `/ws/watch/{game}`):
the same messages and frames, but episodes start with `watch` (a trained policy plays) or
`replay` (a recorded episode's actions play again) instead of `start`; an `opener` supplied by
the route turns the message into an actor and a seed. Those episodes go to a `DiscardSink`
(nothing is recorded), take no input, and end when their socket drops (there is no resume).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Protocol

from sqlalchemy.exc import SQLAlchemyError

from app.models import EpisodeStatus
from app.play import protocol
from app.play.actors import Actor, HumanActor
from app.play.conversation import (
    Conversation,
    Player,
    PracticeLookup,
    WatchConversation,
    WatchOpener,
    WebSocketLike,
)
from app.play.episode import EpisodeHistory, EpisodeSink
from app.play.frames import FrameStream
from app.play.places import SharedPlaces, new_place
from app.play.session import Clock, PlaySession
from games import GameSpec

log = logging.getLogger(__name__)


class HistoryStore(Protocol):
    """Where the episodes of dead server processes are found and claimed
    (`app.play.rebuild.EpisodeStore`); both calls do database I/O (the hub runs them threaded)
    and refuse with `protocol.ProtocolError`."""

    def load(self, episode_id: str, participant_id: int, spec: GameSpec) -> EpisodeHistory: ...

    def claim(self, history: EpisodeHistory) -> bool: ...


class PlayHub:
    """The live sessions of this server process, and the sessions waiting for a reconnect.

    A session whose socket dropped is paused and kept for `resume_timeout_s`; a `resume` from
    the same participant within that time re-attaches it at the same step, otherwise it ends as
    `abandoned`. `shutdown()` ends every live session as `interrupted`.
    """

    def __init__(
        self,
        sink: EpisodeSink,
        games: Mapping[str, GameSpec],
        resume_timeout_s: float = 120.0,
        *,
        max_games: int | None = None,
        games_per_participant: int | None = None,
        max_paused: int | None = None,
        games_per_address: int | None = None,
        paused_per_address: int | None = None,
        recording_stalled: Callable[[], str | None] = lambda: None,
        practice_lookup: PracticeLookup | None = None,
        history_store: HistoryStore | None = None,
        places: SharedPlaces | None = None,
    ) -> None:
        self.sink = sink
        self.games = games
        self.resume_timeout_s = resume_timeout_s
        self.max_games = max_games
        self.games_per_participant = games_per_participant
        self.max_paused = max_paused
        self.games_per_address = games_per_address
        self.paused_per_address = paused_per_address
        self.recording_stalled = recording_stalled
        self.practice_lookup = practice_lookup
        self.history_store = history_store
        self.sessions: dict[str, PlaySession] = {}
        self.paused: dict[str, PlaySession] = {}
        """Sessions whose socket dropped, waiting for a resume, the longest waiting first."""
        self.addresses: dict[str, str] = {}
        """The client address of each participant's session (by episode id), where known."""
        self._abandon_timers: dict[str, asyncio.TimerHandle] = {}
        self._background: set[asyncio.Task[None]] = set()
        self.places = places
        """Where the address caps are counted across processes (None: in this process)."""
        self._place_of: dict[str, str] = {}
        """The shared place of each participant's session that has one (by episode id)."""
        self._place_writer = (
            ThreadPoolExecutor(1, thread_name_prefix="game-places") if places is not None else None
        )
        """One thread for the places' database I/O, so a game's updates apply in order."""

    @property
    def running_games(self) -> int:
        """Live sessions that have a socket (the paused ones do not tick)."""
        return len(self.sessions) - len(self.paused)

    def _running_from(self, address: str) -> int:
        return sum(
            1
            for episode, known in self.addresses.items()
            if known == address and episode in self.sessions and episode not in self.paused
        )

    async def admit(self, participant_id: int | None, address: str | None = None) -> str | None:
        """Make room for a new game of `participant_id` (None: staff) from `address`, or refuse
        it; the game's shared place (for `create_session`), when `places` counts the address.

        The participant's paused games end first (`abandoned`, `ended_by` `replaced`): a
        participant keeps at most one paused game, and a new start ends it. Then
        `already_playing` when the participant has `games_per_participant` games running on
        other sockets, `server_busy` when `address` runs `games_per_address` participants'
        games (on every live process, with `places`), and `server_busy` when `max_games` games
        run in this process. With `places` the address's place is taken last, once nothing else
        refuses the game; should the database fail, this process's own count decides."""
        shared = (
            self.places is not None
            and participant_id is not None
            and address is not None
            and self.games_per_address is not None
        )
        if participant_id is not None:
            for session in [s for s in self.paused.values() if s.participant_id == participant_id]:
                await session.end(EpisodeStatus.ABANDONED, "replaced")
            mine = sum(
                1
                for session in self.sessions.values()
                if session.participant_id == participant_id
                and session.episode_id not in self.paused
            )
            if self.games_per_participant is not None and mine >= self.games_per_participant:
                raise protocol.ProtocolError(
                    "already_playing",
                    f"you have {mine} game(s) running on another connection; finish or stop "
                    "it first",
                )
            if (
                not shared
                and address is not None
                and self.games_per_address is not None
                and self._running_from(address) >= self.games_per_address
            ):
                raise self._address_busy(address)
        if self.max_games is not None and self.running_games >= self.max_games:
            raise protocol.ProtocolError(
                "server_busy",
                f"the server runs as many games as it can ({self.max_games}); try again in a "
                "minute",
            )
        stalled = self.recording_stalled()
        if stalled is not None and participant_id is not None:
            raise protocol.ProtocolError(
                "recording_stalled", f"games cannot be recorded right now ({stalled})"
            )
        if not shared or self.places is None or address is None:
            return None
        place = new_place()
        try:
            taken = await self._on_place_writer(
                self.places.take, place, address, self.games_per_address
            )
        except SQLAlchemyError as error:
            log.warning("game places unavailable, counting this process's games: %s", error)
            if self.games_per_address is not None:
                if self._running_from(address) >= self.games_per_address:
                    raise self._address_busy(address) from None
            return None
        if not taken:
            raise self._address_busy(address)
        return place

    def _address_busy(self, address: str) -> protocol.ProtocolError:
        return protocol.ProtocolError(
            "server_busy",
            f"{address} runs as many games at once as one address may "
            f"({self.games_per_address}); try again when one of them has ended",
        )

    async def _on_place_writer(self, call: Callable[..., Any], *args: Any) -> Any:
        """`call(*args)` on the places' thread, awaited."""
        assert self._place_writer is not None
        return await asyncio.wrap_future(self._place_writer.submit(call, *args))

    def _place_later(self, call: Callable[..., Any], *args: Any) -> None:
        """`call(*args)` on the places' thread, not awaited (a failure is logged)."""
        if self._place_writer is None:
            return
        try:
            future = self._place_writer.submit(call, *args)
        except RuntimeError:  # after `shutdown`: the process's places go with its instance row
            return
        future.add_done_callback(_log_place_failure)

    def create_session(
        self,
        spec: GameSpec,
        actor: Actor,
        *,
        seed: int | None = None,
        participant_id: int | None = None,
        assignment_id: int | None = None,
        address: str | None = None,
        clock: Clock | None = None,
        sink: EpisodeSink | None = None,
        place: str | None = None,
    ) -> PlaySession:
        """A session in this hub, played from `address`, holding the shared `place` that
        `admit` took; `sink` overrides the hub's recorder (watched episodes)."""
        session = PlaySession(
            spec,
            actor,
            sink if sink is not None else self.sink,
            seed=seed,
            participant_id=participant_id,
            assignment_id=assignment_id,
            clock=clock,
            on_end=self._forget,
        )
        self.sessions[session.episode_id] = session
        if address is not None and participant_id is not None:
            self.addresses[session.episode_id] = address
        if place is not None:
            self._place_of[session.episode_id] = place
        return session

    def _forget(self, session: PlaySession) -> None:
        self.sessions.pop(session.episode_id, None)
        self.paused.pop(session.episode_id, None)
        self.addresses.pop(session.episode_id, None)
        place = self._place_of.pop(session.episode_id, None)
        if place is not None and self.places is not None:
            self._place_later(self.places.release, place)
        timer = self._abandon_timers.pop(session.episode_id, None)
        if timer is not None:
            timer.cancel()

    def orphan(self, session: PlaySession) -> None:
        """The socket of a running session dropped: pause it and wait for a `resume`."""
        session.detach()
        session.record_event("disconnect")
        session.pause("disconnect")
        loop = asyncio.get_running_loop()
        self._abandon_timers[session.episode_id] = loop.call_later(
            self.resume_timeout_s, self._abandon, session
        )
        self.paused[session.episode_id] = session
        # A participant keeps one paused game; an address at most `paused_per_address`, all of
        # them together at most `max_paused`. Beyond a bound the address's own longest waiting
        # game ends first, so one address's churn cannot end everyone else's.
        for other in list(self.paused.values()):
            if other is not session and other.participant_id == session.participant_id:
                self._abandon(other, "replaced")
        address = self.addresses.get(session.episode_id)
        same_address = [
            other
            for other in self.paused.values()
            if other is not session
            and address is not None
            and self.addresses.get(other.episode_id) == address
        ]
        while self.paused_per_address is not None and len(same_address) >= self.paused_per_address:
            self._abandon(same_address.pop(0), "evicted")
        while self.max_paused is not None and len(self.paused) > self.max_paused:
            victim = same_address.pop(0) if same_address else next(iter(self.paused.values()))
            self._abandon(victim, "evicted")
        place = self._place_of.get(session.episode_id)
        if place is not None and self.places is not None and address is not None:
            self._place_later(self.places.pause, place)
            task = asyncio.create_task(self._bound_paused_across_processes(address))
            self._background.add(task)
            task.add_done_callback(self._background.discard)

    async def _bound_paused_across_processes(self, address: str) -> None:
        """Keep `paused_per_address` over every live process: while the address's paused games
        here and elsewhere are more, its longest waiting game here ends (`evicted`), the one
        just paused last (this process cannot end another's)."""
        if self.places is None or self.paused_per_address is None:
            return
        try:
            elsewhere = await self._on_place_writer(self.places.paused_elsewhere, address)
        except SQLAlchemyError as error:
            log.warning("game places unavailable, bounding this process's paused games: %s", error)
            return
        except RuntimeError:  # the hub shut down meanwhile
            return
        mine = [s for s in self.paused.values() if self.addresses.get(s.episode_id) == address]
        while mine and elsewhere + len(mine) > self.paused_per_address:
            self._abandon(mine.pop(0), "evicted")

    def _abandon(self, session: PlaySession, ended_by: str = "disconnect") -> None:
        timer = self._abandon_timers.pop(session.episode_id, None)
        if timer is not None:
            timer.cancel()
        self.paused.pop(session.episode_id, None)
        task = asyncio.create_task(session.end(EpisodeStatus.ABANDONED, ended_by))
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    def adopt(
        self, episode_id: str, player: Player, stream: FrameStream, spec: GameSpec
    ) -> PlaySession:
        """Re-attach a paused session to a reconnected socket of the same participant and the
        same game (`spec`, the game of the socket): another game's socket gets `wrong_game`, and
        the episode goes on waiting for its own."""
        session = self.sessions.get(episode_id)
        if (
            session is None
            or player.participant_id is None
            or session.participant_id != player.participant_id
        ):
            raise protocol.ProtocolError(
                "unknown_episode",
                f"no episode {episode_id[:64]!r} of yours is waiting to be resumed",
            )
        if session.spec.name != spec.name:
            raise protocol.ProtocolError(
                "wrong_game",
                f"episode {episode_id[:64]!r} is a game of {session.spec.name}, not of "
                f"{spec.name}: resume it on /ws/play/{session.spec.name}",
            )
        if session.stream is not None:
            raise protocol.ProtocolError(
                "unknown_episode",
                f"no episode {episode_id[:64]!r} of yours is waiting to be resumed",
            )
        timer = self._abandon_timers.pop(episode_id, None)
        if timer is not None:
            timer.cancel()
        self.paused.pop(episode_id, None)
        session.attach(stream)
        place = self._place_of.get(episode_id)
        if place is not None and self.places is not None:
            self._place_later(self.places.resume, place)
        session.record_event("reconnect")
        # A fresh page starts visible; if it is hidden it says so with `visibility`.
        session.unpause("hidden")
        session.unpause("disconnect")
        session.announce_resume()
        return session

    async def resume(
        self, episode_id: str, player: Player, stream: FrameStream, spec: GameSpec
    ) -> PlaySession:
        """`resume`: re-attach a paused session of this process (`adopt`), or, with a
        `history_store`, rebuild an episode another process left when it died (`rebuild`)."""
        if episode_id in self.sessions or self.history_store is None:
            return self.adopt(episode_id, player, stream, spec)
        return await self.rebuild(episode_id, player, stream, spec, self.history_store)

    async def rebuild(
        self,
        episode_id: str,
        player: Player,
        stream: FrameStream,
        spec: GameSpec,
        store: HistoryStore,
    ) -> PlaySession:
        """Take over the episode of a dead process: load its history, replay it off the event
        loop (other players' games keep ticking), claim it, and go on where its stored steps
        end, on this socket. Refusals are the protocol's (`unknown_episode`, `wrong_game`,
        `not_replayable`, `server_busy`)."""
        if player.participant_id is None:
            raise protocol.ProtocolError(
                "unknown_episode",
                f"no episode {episode_id[:64]!r} of yours is waiting to be resumed",
            )
        if self.max_games is not None and self.running_games >= self.max_games:
            raise protocol.ProtocolError(
                "server_busy",
                f"the server runs as many games as it can ({self.max_games}); try again in a "
                "minute",
            )
        history = await asyncio.to_thread(store.load, episode_id, player.participant_id, spec)
        session = PlaySession(
            spec,
            HumanActor(spec),
            self.sink,
            seed=history.seed,
            participant_id=player.participant_id,
            on_end=self._forget,
            episode_id=history.episode_id,
        )
        try:
            await asyncio.to_thread(session.replay, history)
        except ValueError as error:
            session.env.close()
            raise protocol.ProtocolError(
                "not_replayable", f"episode {episode_id[:64]!r} cannot be rebuilt: {error}"
            ) from None
        if history.episode_id in self.sessions or not await asyncio.to_thread(store.claim, history):
            session.env.close()
            raise protocol.ProtocolError(
                "unknown_episode",
                f"episode {episode_id[:64]!r} was resumed elsewhere meanwhile",
            )
        self.sessions[session.episode_id] = session
        if player.address is not None:
            self.addresses[session.episode_id] = player.address
            if self.places is not None:
                # It ran before under the address's cap: it takes its place unasked.
                place = new_place()
                self._place_of[session.episode_id] = place
                self._place_later(self.places.take, place, player.address, None)
        session.attach(stream)
        session.record_event(
            "reconnect",
            {
                "rebuilt": True,
                "from_instance": history.previous_instance,
                "from_status": history.previous_status,
            },
        )
        session.continue_rebuilt()
        return session

    async def watch_recorder(self, every_s: float = 1.0) -> None:
        """Tell every player once when recording stalls (`recording_stalled`, non-fatal: the
        game goes on, its steps wait in memory), and again after it recovered and stalled anew.
        The notice belongs to the socket it went to: a game that comes back on a new socket
        while the stall lasts (a reload, a resume after a dropped connection) is told there.
        Runs until cancelled."""
        told: dict[str, FrameStream] = {}  # episode id → the stream told in this stall
        while True:
            await asyncio.sleep(every_s)
            reason = self.recording_stalled()
            if reason is None:
                told.clear()
                continue
            told = {episode: stream for episode, stream in told.items() if episode in self.sessions}
            message = protocol.error_message(
                "recording_stalled",
                f"your game cannot be saved right now ({reason}); it is kept and saved "
                "when the server recovers",
            )
            for session in list(self.sessions.values()):
                stream = session.stream
                if stream is None or session.participant_id is None:
                    continue
                if told.get(session.episode_id) is not stream:
                    stream.send_json(message)
                    told[session.episode_id] = stream

    async def shutdown(self) -> None:
        for timer in self._abandon_timers.values():
            timer.cancel()
        self._abandon_timers.clear()
        self.paused.clear()
        for session in list(self.sessions.values()):
            await session.end(EpisodeStatus.INTERRUPTED, "shutdown")
        if self._place_writer is not None:
            await asyncio.to_thread(self._place_writer.shutdown)

    async def serve(self, websocket: WebSocketLike, spec: GameSpec, player: Player) -> None:
        """Hold the conversation of one accepted WebSocket until it closes."""
        conversation = Conversation(self, websocket, spec, player)
        await conversation.run()

    async def watch(self, websocket: WebSocketLike, spec: GameSpec, opener: WatchOpener) -> None:
        """Hold the conversation of one accepted staff socket (`watch` / `replay`) until it
        closes; its episodes are not recorded."""
        conversation = WatchConversation(self, websocket, spec, opener)
        await conversation.run()


def _log_place_failure(future: Future[Any]) -> None:
    error = future.exception()
    if error is not None:
        log.warning("a game place was not updated: %s", error)
