"""One socket's conversation with the hub: parse each client message (`app.play.protocol`),
rate-limit, dispatch, and answer errors with the protocol's codes.

`Conversation` is a player's socket (`/ws/play/{game}`: `start`, `resume`, input); a socket
that drops mid-game leaves its episode paused with the hub for a `resume`.
`WatchConversation` is a staff socket (`/ws/watch/{game}`): episodes start with `watch` or
`replay` through the route's `opener`, go to a `DiscardSink`, take no input, and end when their
socket drops. The hub (`app.play.hub.PlayHub`) starts one per accepted socket; this module
sees it only through `ConversationHub`, so it imports nothing of the hub.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from app.models import EpisodeStatus
from app.play import protocol
from app.play.actors import Actor, HumanActor
from app.play.episode import DiscardSink, EpisodeSink, SessionState
from app.play.frames import FrameStream
from app.play.session import PlaySession
from games import GameSpec

MAX_ERRORS_PER_CONNECTION = 50
"""Non-fatal protocol errors a connection may make before it is closed (1008)."""


@dataclass(frozen=True)
class Player:
    """Who is on the other end of a socket: a participant, whether they consented, and the
    client address the socket came from (`app.web.limits.client_address`; None: unknown)."""

    participant_id: int | None
    consented: bool
    address: str | None = None


PracticeLookup = Callable[[int, str, str], Awaitable[int]]
"""`(participant_id, assignment token, game) -> assignment id`: the assignment of a `start`
message's `assignment` field, which must be the participant's own, of a study with practice in
this game; raises `protocol.ProtocolError` (`unknown_assignment`, `wrong_game`) otherwise."""


WatchRequest = protocol.WatchMessage | protocol.ReplayMessage
WatchOpener = Callable[[WatchRequest], Awaitable[tuple[Actor, int | None]]]
"""Turns a `watch` or `replay` message into the actor and seed of the episode to show; raises
`protocol.ProtocolError` (e.g. `unknown_policy`, `forbidden`) to refuse it."""


class WebSocketLike(Protocol):
    """The parts of Starlette's WebSocket the conversation uses."""

    async def receive(self) -> Mapping[str, Any]: ...

    async def send_text(self, data: str) -> None: ...

    async def send_bytes(self, data: bytes) -> None: ...

    async def close(self, code: int = 1000, reason: str | None = None) -> None: ...


class ConversationHub(Protocol):
    """The parts of `app.play.hub.PlayHub` a conversation uses: admission, sessions, resume."""

    practice_lookup: PracticeLookup | None

    async def admit(self, participant_id: int | None, address: str | None = None) -> str | None: ...

    def create_session(
        self,
        spec: GameSpec,
        actor: Actor,
        *,
        seed: int | None = None,
        participant_id: int | None = None,
        assignment_id: int | None = None,
        address: str | None = None,
        sink: EpisodeSink | None = None,
        place: str | None = None,
    ) -> PlaySession: ...

    def orphan(self, session: PlaySession) -> None: ...

    async def resume(
        self, episode_id: str, player: Player, stream: FrameStream, spec: GameSpec
    ) -> PlaySession: ...


class Conversation:
    """One socket's message loop: parse, rate-limit, dispatch, answer errors."""

    def __init__(
        self, hub: ConversationHub, websocket: WebSocketLike, spec: GameSpec, player: Player
    ) -> None:
        self.hub = hub
        self.websocket = websocket
        self.spec = spec
        self.player = player
        self.stream = FrameStream(websocket)
        self.limiter = protocol.MessageRateLimiter()
        self.known_keys = frozenset(spec.make_key_map().keys)
        self.session: PlaySession | None = None
        self.errors = 0

    async def run(self) -> None:
        try:
            while True:
                message = await self.websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                raw = message.get("text")
                if raw is None:
                    raw = message.get("bytes") or b""
                try:
                    if not self.limiter.allow(time.monotonic()):
                        raise protocol.ProtocolError(
                            "rate_limited",
                            f"more than {protocol.MAX_MESSAGES_PER_SECOND} messages a second",
                            protocol.CLOSE_POLICY,
                        )
                    await self._dispatch(protocol.parse_client_message(raw, self.known_keys))
                except protocol.ProtocolError as error:
                    if not await self._refuse(error):
                        return
        finally:
            await self.stream.close()
            session = self.session
            if (
                session is not None
                and session.state != SessionState.ENDED
                and session.stream is self.stream
            ):
                await self._socket_dropped(session)

    async def _socket_dropped(self, session: PlaySession) -> None:
        """A running episode lost its socket: wait for its participant to `resume` it."""
        self.hub.orphan(session)

    async def _refuse(self, error: protocol.ProtocolError) -> bool:
        """Answer an error; False when the socket has been closed because of it."""
        self.errors += 1
        if error.close_code is None and self.errors > MAX_ERRORS_PER_CONNECTION:
            error = protocol.ProtocolError(
                "too_many_errors",
                f"more than {MAX_ERRORS_PER_CONNECTION} bad messages on one connection",
                protocol.CLOSE_POLICY,
            )
        self.stream.send_json(error.to_message())
        if error.close_code is None:
            return True
        await self.stream.flush()
        await self.stream.close()
        with contextlib.suppress(Exception):
            await self.websocket.close(error.close_code, error.code)
        return False

    def _active(self) -> PlaySession:
        if self.session is None or self.session.state == SessionState.ENDED:
            raise protocol.ProtocolError("no_episode", "send 'start' or 'resume' first")
        return self.session

    async def _dispatch(self, message: protocol.ClientMessage) -> None:
        if isinstance(message, protocol.AckMessage):
            if not self.stream.ack(message.seq):
                raise protocol.ProtocolError(
                    "bad_ack", f"frame {message.seq} was never sent on this connection"
                )
        elif isinstance(message, protocol.InputMessage):
            session = self._active()
            actor = session.actor
            if not actor.takes_input:
                raise protocol.ProtocolError("bad_state", "this episode takes no input")
            if message.id <= actor.input_id:
                raise protocol.ProtocolError(
                    "stale_input",
                    f"input id {message.id} is not above the last one ({actor.input_id})",
                )
            try:
                actor.apply_input(message.id, message.keys, message.axes, message.seen)
            except ValueError as error:
                raise protocol.ProtocolError("bad_message", f"input refused: {error}") from None
        elif isinstance(message, protocol.StartMessage):
            self._ensure_idle()
            if not self.player.consented or self.player.participant_id is None:
                raise protocol.ProtocolError(
                    "consent_required",
                    "create a participant with consent (POST /api/participants) before playing",
                )
            assignment_id = None
            if message.assignment is not None:
                if self.hub.practice_lookup is None:
                    raise protocol.ProtocolError(
                        "unknown_assignment", "this server plays no study practice games"
                    )
                assignment_id = await self.hub.practice_lookup(
                    self.player.participant_id, message.assignment, self.spec.name
                )
            place = await self.hub.admit(self.player.participant_id, self.player.address)
            session = self.hub.create_session(
                self.spec,
                HumanActor(self.spec),
                seed=message.seed,
                participant_id=self.player.participant_id,
                assignment_id=assignment_id,
                address=self.player.address,
                place=place,
            )
            self.session = session
            session.attach(self.stream)
            session.start()
        elif isinstance(message, protocol.ResumeMessage):
            self._ensure_idle()
            self.session = await self.hub.resume(
                message.episode, self.player, self.stream, self.spec
            )
        elif isinstance(message, protocol.StopMessage):
            await self._active().end(EpisodeStatus.ABANDONED, "stop")
        elif isinstance(message, protocol.VisibilityMessage):
            session = self._active()
            if message.hidden:
                session.pause("hidden")
            else:
                session.unpause("hidden")
        elif isinstance(message, protocol.WatchMessage | protocol.ReplayMessage):
            raise protocol.ProtocolError(
                "unknown_type",
                f"'{message.type}' is not a play message; staff watch on /ws/watch/{{game}}",
            )

    def _ensure_idle(self) -> None:
        if self.session is not None and self.session.state != SessionState.ENDED:
            raise protocol.ProtocolError(
                "already_playing", f"episode {self.session.episode_id} is still running"
            )


class WatchConversation(Conversation):
    """A staff socket: `watch` and `replay` start episodes nobody plays and nothing records."""

    def __init__(
        self, hub: ConversationHub, websocket: WebSocketLike, spec: GameSpec, opener: WatchOpener
    ) -> None:
        super().__init__(hub, websocket, spec, Player(participant_id=None, consented=False))
        self.opener = opener

    async def _dispatch(self, message: protocol.ClientMessage) -> None:
        if isinstance(message, protocol.WatchMessage | protocol.ReplayMessage):
            self._ensure_idle()
            await self.hub.admit(None)
            actor, seed = await self.opener(message)
            session = self.hub.create_session(self.spec, actor, seed=seed, sink=DiscardSink())
            self.session = session
            session.attach(self.stream)
            session.start()
        elif isinstance(message, protocol.StartMessage | protocol.ResumeMessage):
            raise protocol.ProtocolError(
                "bad_state", "this socket watches: send 'watch' or 'replay' to start an episode"
            )
        else:
            await super()._dispatch(message)

    async def _socket_dropped(self, session: PlaySession) -> None:
        """Nobody is watching any more, and nothing waits to be resumed: end the episode."""
        await session.end(EpisodeStatus.ABANDONED, "disconnect")
