"""The play session: a game that ticks in real time, streams its frames and records every step.

A `PlaySession` is one episode of one game. Its game loop runs on its own asyncio task at the
game's tick rate (`GameSpec.fps`) whatever the network does: each tick asks the session's
`Actor` for an action, steps the env, hands the step to the recorder (which never blocks: it
queues for a writer thread) and offers the rendered frame to the attached `FrameStream`.

A `FrameStream` is the server side of one WebSocket connection. It keeps a one-slot latest
frame and a sender task driven by acks: a frame is JPEG-encoded and sent only while fewer than
`MAX_FRAMES_IN_FLIGHT` frames are unacknowledged, so a slow client gets fewer frames, never a
backlog, and the game loop never awaits a send (a send to a stalled client keeps succeeding for
~140 frames before it blocks, see DESIGN.md).

Actors are what make people, scripted bots and trained policies go through the same door:

- `HumanActor`: the keys a person holds (set by `input` messages), through the game's key map;
- `BotActor`: a scripted demonstrator's held keys, through the same key map;
- `PolicyActor`: a trained policy's `act(observation)`.

A session pauses when its tab is hidden or its socket drops, and resumes where it stopped;
`PlayHub` keeps paused sessions of dropped sockets for `resume_timeout_s` for their participant
to `resume`, then ends them as `abandoned`.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import logging
import secrets
import time
import uuid
from collections import deque
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np

from app import protocol
from games import GameSpec

log = logging.getLogger(__name__)

MAX_FRAMES_IN_FLIGHT = 2
JPEG_QUALITY = 80
HUD_PER_SECOND = 4
MAX_TICKS_BEHIND = 5
"""A loop more than this many ticks late (an overloaded CPU) drops the lost time instead of
stepping in a burst: a burst of steps the player never saw would make poor demonstrations."""


# ----------------------------------------------------------------------------------------------
# Actors


@dataclass(frozen=True)
class Decision:
    """An actor's answer for one tick: the env action and what it was based on."""

    action: Any
    input_id: int = 0
    """The newest input id in effect (0 when no input message drives the actor)."""
    seen_seq: int = 0
    """The seq of the newest frame on the player's screen when that input was made."""
    keys: tuple[str, ...] = ()


class Actor(Protocol):
    source: str
    """`human`, `bot` or `policy`: stored with the episode, so bot data never passes as human."""
    name: str | None
    policy_id: int | None
    """The `policies` row of a trained policy's episodes; None for people and bots."""

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None: ...

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision: ...


class HumanActor:
    """A person: the held-key set and gamepad axes of the latest `input` message."""

    source = "human"
    name: str | None = None
    policy_id: int | None = None

    def __init__(self, spec: GameSpec) -> None:
        self.key_map = spec.make_key_map()
        self.keys: frozenset[str] = frozenset()
        self.axes: tuple[float, ...] | None = None
        self.input_id = 0
        self.seen_seq = 0

    def set_input(
        self, input_id: int, keys: Sequence[str], axes: Sequence[float] | None, seen: int
    ) -> None:
        self.input_id = input_id
        self.keys = frozenset(keys)
        self.axes = tuple(axes) if axes is not None else None
        self.seen_seq = seen

    def check(self, keys: Sequence[str], axes: Sequence[float] | None) -> None:
        """Raise ValueError if the key map would refuse this input (e.g. the wrong number of
        axes); tried on a copy, since a key map may carry state."""
        copy.deepcopy(self.key_map)(frozenset(keys), axes)

    def release_all(self) -> None:
        """Release every key (the socket dropped: nobody is holding them any more)."""
        self.keys = frozenset()
        self.axes = None

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None:
        self.key_map.reset()

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision:
        action = self.key_map(self.keys, self.axes)
        return Decision(action, self.input_id, self.seen_seq, tuple(sorted(self.keys)))


class BotActor:
    """A scripted demonstrator of the game, playing through the key map a person uses."""

    source = "bot"
    policy_id: int | None = None

    def __init__(self, spec: GameSpec, bot_name: str, seed: int | None = None) -> None:
        if bot_name not in spec.bots:
            raise ValueError(
                f"game {spec.name!r} has no bot {bot_name!r}; it has {sorted(spec.bots)}"
            )
        self.name = bot_name
        self.bot = spec.bots[bot_name]()
        self.key_map = spec.make_key_map()
        self.seed = seed

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None:
        self.bot.reset(self.seed)
        self.key_map.reset()

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision:
        keys = self.bot.held_keys(observation, info)
        return Decision(self.key_map(keys), keys=tuple(sorted(keys)))


class PolicyActor:
    """A trained policy (an object with `act(observation)`, e.g. `agents.policy.load_policy`)."""

    source = "policy"

    def __init__(self, policy: Any, name: str, policy_id: int | None = None) -> None:
        self.policy = policy
        self.name = name
        self.policy_id = policy_id

    def reset(self, observation: Any, info: Mapping[str, Any]) -> None:
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()

    def decide(self, observation: Any, info: Mapping[str, Any]) -> Decision:
        return Decision(self.policy.act(observation))


# ----------------------------------------------------------------------------------------------
# Recording interface (implemented by app.recorder.Recorder)


@dataclass(frozen=True)
class EpisodeStart:
    episode_id: str
    game: str
    game_version: str
    seed: int
    source: str
    source_name: str | None
    participant_id: int | None
    fps: int
    observation: Any
    """The reset observation (observation 0 of N+1): its dtype and shape hold for the episode."""
    started_at: float
    policy_id: int | None = None


@dataclass(frozen=True)
class StepRecord:
    index: int
    action: Any
    reward: float
    terminated: bool
    truncated: bool
    observation: Any
    """The observation the action was taken in (observation `index` of N+1)."""
    input_id: int
    seen_seq: int
    wall_time: float
    info: dict[str, Any]


@dataclass(frozen=True)
class EpisodeEnd:
    episode_id: str
    status: str
    """completed, interrupted or abandoned (see `app.models.EpisodeStatus`)."""
    score: float
    steps: int
    final_observation: Any
    """The observation after the last step (observation N of N+1)."""
    ended_at: float
    flags: dict[str, Any]
    """Why an episode ended early, e.g. {"ended_by": "stop"}."""


class EpisodeSink(Protocol):
    """Where a session's episode goes; every call returns at once (no database I/O inline)."""

    def start_episode(self, start: EpisodeStart) -> None: ...

    def append_step(self, episode_id: str, step: StepRecord) -> None: ...

    def add_event(self, episode_id: str, kind: str, step: int, detail: dict[str, Any]) -> None: ...

    def finish_episode(self, end: EpisodeEnd) -> None: ...


# ----------------------------------------------------------------------------------------------
# Frames


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """JPEG bytes of an RGB frame (H, W, 3) uint8."""
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return encoded.tobytes()


class Connection(Protocol):
    """The two sends a `FrameStream` needs; Starlette's WebSocket has both."""

    async def send_text(self, data: str) -> None: ...

    async def send_bytes(self, data: bytes) -> None: ...


@dataclass
class _Frame:
    seq: int
    step: int
    input_id: int
    flags: int
    rgb: np.ndarray


class FrameStream:
    """One connection's outbox: a one-slot latest frame, text messages, and the sender task.

    `offer` and `send_json` never await; the sender task sends text messages in order, then the
    latest frame while fewer than `MAX_FRAMES_IN_FLIGHT` frames await their ack. A HUD message
    replaces an unsent one (only the newest score matters).
    """

    def __init__(self, connection: Connection) -> None:
        self.connection = connection
        self._latest: _Frame | None = None
        self._texts: deque[str] = deque()
        self._hud: str | None = None
        self._unacked: deque[int] = deque()
        self._last_sent_seq = -1
        self._wake = asyncio.Event()
        self._closed = False
        self.frames_sent = 0
        self._task = asyncio.create_task(self._send_loop(), name="frame-sender")

    @property
    def closed(self) -> bool:
        return self._closed

    def offer(self, seq: int, step: int, input_id: int, flags: int, rgb: np.ndarray) -> None:
        self._latest = _Frame(seq, step, input_id, flags, rgb)
        self._wake.set()

    def send_json(self, message: Mapping[str, Any]) -> None:
        self._texts.append(protocol.dumps(message))
        self._wake.set()

    def send_hud(self, message: Mapping[str, Any]) -> None:
        self._hud = protocol.dumps(message)
        self._wake.set()

    def ack(self, seq: int) -> bool:
        """Acknowledge every sent frame up to `seq`; False if `seq` was never sent."""
        if seq > self._last_sent_seq:
            return False
        while self._unacked and self._unacked[0] <= seq:
            self._unacked.popleft()
        latest = self._latest
        if latest is not None and latest.seq > self._last_sent_seq:
            # Wake the sender only for a frame the full window held back: most acks arrive
            # after the latest frame went out, and `offer` wakes it for the next one.
            self._wake.set()
        return True

    def reset_acks(self) -> None:
        """Forget unacknowledged frames (a new episode starts on this connection)."""
        self._unacked.clear()
        self._last_sent_seq = -1
        self._latest = None

    async def flush(self, timeout: float = 2.0) -> None:
        """Wait until every queued text message has been sent (or `timeout` passes)."""
        deadline = time.monotonic() + timeout
        while (self._texts or self._hud) and not self._closed and time.monotonic() < deadline:
            await asyncio.sleep(0.005)

    async def close(self) -> None:
        self._closed = True
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await self._task

    async def _send_loop(self) -> None:
        try:
            while True:
                await self._wake.wait()
                self._wake.clear()
                while self._texts:
                    await self.connection.send_text(self._texts.popleft())
                if self._hud is not None:
                    hud, self._hud = self._hud, None
                    await self.connection.send_text(hud)
                frame = self._latest
                if (
                    frame is not None
                    and frame.seq > self._last_sent_seq
                    and len(self._unacked) < MAX_FRAMES_IN_FLIGHT
                ):
                    payload = protocol.pack_header(
                        frame.seq, frame.step, frame.input_id, frame.flags
                    ) + encode_jpeg(frame.rgb)
                    self._last_sent_seq = frame.seq
                    self._unacked.append(frame.seq)
                    await self.connection.send_bytes(payload)
                    self.frames_sent += 1
        except asyncio.CancelledError:
            raise
        except Exception as error:  # the socket went away; the connection handler notices
            log.debug("frame sender stopped: %s", error)
            self._closed = True


# ----------------------------------------------------------------------------------------------
# The session


class Clock(Protocol):
    def now(self) -> float: ...

    async def sleep_until(self, deadline: float) -> None: ...


class RealTimeClock:
    """Ticks in wall-clock time: what a person plays against."""

    def now(self) -> float:
        return asyncio.get_running_loop().time()

    async def sleep_until(self, deadline: float) -> None:
        delay = deadline - self.now()
        await asyncio.sleep(max(delay, 0.0))


class FastClock:
    """Ticks as fast as the CPU allows (bots recorded in-process); yields to the loop each tick."""

    def __init__(self) -> None:
        self._now = 0.0

    def now(self) -> float:
        return self._now

    async def sleep_until(self, deadline: float) -> None:
        self._now = max(self._now, deadline)
        await asyncio.sleep(0)


RUNNING, PAUSED, ENDED = "running", "paused", "ended"


@dataclass
class _Scoreboard:
    rewards: list[float] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)


class PlaySession:
    """One episode of one game, driven by one actor, ticking at the game's rate."""

    def __init__(
        self,
        spec: GameSpec,
        actor: Actor,
        sink: EpisodeSink,
        *,
        seed: int | None = None,
        participant_id: int | None = None,
        clock: Clock | None = None,
        on_end: Callable[[PlaySession], Awaitable[None] | None] | None = None,
    ) -> None:
        self.spec = spec
        self.actor = actor
        self.sink = sink
        self.seed = seed if seed is not None else secrets.randbelow(2**31)
        self.participant_id = participant_id
        self.clock = clock or RealTimeClock()
        self.on_end = on_end
        self.episode_id = str(uuid.uuid4())
        self.env = spec.make_play_env()
        self.max_steps = round(spec.fps * spec.duration_s)
        self.step_index = 0
        self.seq = 0
        self.state = PAUSED
        self.stream: FrameStream | None = None
        self.pause_reasons: set[str] = set()
        self.width = 0
        self.height = 0
        self._observation: Any = None
        self._info: dict[str, Any] = {}
        self._last_input_id = 0
        self._scores = _Scoreboard()
        self._unpaused = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self.done = asyncio.Event()

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Reset the env, record the episode's start, send `episode` and start ticking."""
        observation, info = self.env.reset(seed=self.seed)
        self._observation, self._info = observation, dict(info)
        self.actor.reset(observation, info)
        rgb = self._render()
        self.height, self.width = rgb.shape[:2]
        self.sink.start_episode(
            EpisodeStart(
                episode_id=self.episode_id,
                game=self.spec.name,
                game_version=self.spec.version,
                seed=self.seed,
                source=self.actor.source,
                source_name=self.actor.name,
                participant_id=self.participant_id,
                fps=self.spec.fps,
                observation=observation,
                started_at=time.time(),
                policy_id=self.actor.policy_id,
            )
        )
        self.state = RUNNING
        self._unpaused.set()
        self._announce()
        self._task = asyncio.create_task(self._run(), name=f"game-{self.episode_id[:8]}")

    def attach(self, stream: FrameStream) -> None:
        self.stream = stream
        stream.reset_acks()

    def detach(self) -> None:
        self.stream = None
        if isinstance(self.actor, HumanActor):
            self.actor.release_all()

    def announce_resume(self) -> None:
        """Tell a reconnected client where the episode stands, with the current frame."""
        self._announce(protocol.FLAG_RESUMED | self._pause_flag())

    def pause(self, reason: str) -> None:
        if self.state == ENDED or reason in self.pause_reasons:
            return
        self.pause_reasons.add(reason)
        self.sink.add_event(self.episode_id, "pause", self.step_index, {"reason": reason})
        self.state = PAUSED
        self._unpaused.clear()
        self._send_hud()

    def unpause(self, reason: str) -> None:
        if self.state == ENDED or reason not in self.pause_reasons:
            return
        self.pause_reasons.discard(reason)
        self.sink.add_event(self.episode_id, "resume", self.step_index, {"reason": reason})
        if not self.pause_reasons:
            self.state = RUNNING
            self._unpaused.set()
            self._send_hud()

    def record_event(self, kind: str, detail: dict[str, Any] | None = None) -> None:
        self.sink.add_event(self.episode_id, kind, self.step_index, detail or {})

    async def end(self, status: str, ended_by: str) -> None:
        """End the episode early with `status`; `ended_by` (stop, disconnect, shutdown) is kept
        in the episode's flags so that early endings stay told apart."""
        if self.state == ENDED:
            return
        if self._task is not None and self._task is not asyncio.current_task():
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await self._finish(status, {"ended_by": ended_by})

    @property
    def score(self) -> float:
        return float(self.spec.score(self._scores.rewards, self._scores.infos))

    @property
    def time_left(self) -> float:
        return (self.max_steps - self.step_index) / self.spec.fps

    # -- the game loop --------------------------------------------------------------------------

    async def _run(self) -> None:
        period = 1.0 / self.spec.fps
        next_tick = self.clock.now() + period
        hud_every = max(1, self.spec.fps // HUD_PER_SECOND)
        try:
            while True:
                if self.state == PAUSED:
                    await self._unpaused.wait()
                    next_tick = self.clock.now() + period
                    continue
                await self.clock.sleep_until(next_tick)
                if self.state != RUNNING:
                    continue
                finished = self._tick()
                if finished:
                    await self._finish("completed")
                    return
                if self.step_index % hud_every == 0:
                    self._send_hud()
                next_tick += period
                now = self.clock.now()
                if now > next_tick + MAX_TICKS_BEHIND * period:
                    next_tick = now
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("game loop of episode %s failed", self.episode_id)
            await self._finish("interrupted", {"ended_by": "error"})

    def _tick(self) -> bool:
        decision = self.actor.decide(self._observation, self._info)
        observation, reward, terminated, truncated, info = self.env.step(decision.action)
        index = self.step_index
        self.step_index += 1
        truncated = bool(truncated) or (self.step_index >= self.max_steps and not terminated)
        kept_info = {key: _jsonable(info[key]) for key in self.spec.info_keys if key in info}
        self._scores.rewards.append(float(reward))
        self._scores.infos.append(kept_info)
        self.sink.append_step(
            self.episode_id,
            StepRecord(
                index=index,
                action=_jsonable(decision.action),
                reward=float(reward),
                terminated=bool(terminated),
                truncated=truncated,
                observation=self._observation,
                input_id=decision.input_id,
                seen_seq=decision.seen_seq,
                wall_time=time.time(),
                info={**kept_info, "keys": list(decision.keys)},
            ),
        )
        self._observation, self._info = observation, dict(info)
        self._last_input_id = decision.input_id
        finished = bool(terminated) or truncated
        if self.stream is not None:  # nobody watching (a recorded bot): no frame to render
            self._offer(self._render(), protocol.FLAG_FINAL if finished else 0)
        return finished

    async def _finish(self, status: str, flags: dict[str, Any] | None = None) -> None:
        if self.state == ENDED:
            return
        self.state = ENDED
        self._unpaused.set()
        score = self.score
        self.sink.finish_episode(
            EpisodeEnd(
                episode_id=self.episode_id,
                status=status,
                score=score,
                steps=self.step_index,
                final_observation=self._observation,
                ended_at=time.time(),
                flags=flags or {},
            )
        )
        if self.stream is not None:
            self.stream.send_json(
                protocol.end_message(self.episode_id, score, self.step_index, status)
            )
        self.env.close()
        self.done.set()
        if self.on_end is not None:
            result = self.on_end(self)
            if asyncio.iscoroutine(result):
                await result

    # -- frames and messages --------------------------------------------------------------------

    def _render(self) -> np.ndarray:
        rgb = self.env.render()
        if not isinstance(rgb, np.ndarray):
            raise RuntimeError(f"{self.spec.env_id} render() must return an RGB array")
        return rgb

    def _pause_flag(self) -> int:
        return protocol.FLAG_PAUSED if self.state == PAUSED else 0

    def _offer(self, rgb: np.ndarray, flags: int = 0) -> None:
        self.seq += 1
        if self.stream is not None:
            self.stream.offer(self.seq, self.step_index, self._last_input_id, flags, rgb)

    def _announce(self, flags: int = 0) -> None:
        if self.stream is None or self.state == ENDED:
            return
        self.stream.send_json(
            protocol.episode_message(
                self.episode_id,
                self.spec.name,
                self.spec.fps,
                self.spec.duration_s,
                self.width,
                self.height,
                self.step_index,
            )
        )
        self._send_hud()
        self._offer(self._render(), flags)

    def _send_hud(self) -> None:
        if self.stream is not None:
            hud = protocol.hud_message(self.score, self.time_left)
            hud["paused"] = self.state == PAUSED
            self.stream.send_hud(hud)


def _jsonable(value: Any) -> Any:
    """Env actions and info values (numpy scalars and arrays) as plain JSON values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    return value


# ----------------------------------------------------------------------------------------------
# The hub: every live session of one server process, and the WebSocket conversation


MAX_ERRORS_PER_CONNECTION = 50
"""Non-fatal protocol errors a connection may make before it is closed (1008)."""


@dataclass(frozen=True)
class Player:
    """Who is on the other end of a socket: a participant, and whether they consented."""

    participant_id: int | None
    consented: bool


class WebSocketLike(Protocol):
    """The parts of Starlette's WebSocket the conversation uses."""

    async def receive(self) -> Mapping[str, Any]: ...

    async def send_text(self, data: str) -> None: ...

    async def send_bytes(self, data: bytes) -> None: ...

    async def close(self, code: int = 1000, reason: str | None = None) -> None: ...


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
    ) -> None:
        self.sink = sink
        self.games = games
        self.resume_timeout_s = resume_timeout_s
        self.sessions: dict[str, PlaySession] = {}
        self._abandon_timers: dict[str, asyncio.TimerHandle] = {}
        self._background: set[asyncio.Task[None]] = set()

    def create_session(
        self,
        spec: GameSpec,
        actor: Actor,
        *,
        seed: int | None = None,
        participant_id: int | None = None,
        clock: Clock | None = None,
    ) -> PlaySession:
        session = PlaySession(
            spec,
            actor,
            self.sink,
            seed=seed,
            participant_id=participant_id,
            clock=clock,
            on_end=self._forget,
        )
        self.sessions[session.episode_id] = session
        return session

    def _forget(self, session: PlaySession) -> None:
        self.sessions.pop(session.episode_id, None)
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

    def _abandon(self, session: PlaySession) -> None:
        self._abandon_timers.pop(session.episode_id, None)
        task = asyncio.create_task(session.end("abandoned", "disconnect"))
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    def adopt(self, episode_id: str, player: Player, stream: FrameStream) -> PlaySession:
        """Re-attach a paused session to a reconnected socket of the same participant."""
        session = self.sessions.get(episode_id)
        if (
            session is None
            or session.stream is not None
            or player.participant_id is None
            or session.participant_id != player.participant_id
        ):
            raise protocol.ProtocolError(
                "unknown_episode",
                f"no episode {episode_id[:64]!r} of yours is waiting to be resumed",
            )
        timer = self._abandon_timers.pop(episode_id, None)
        if timer is not None:
            timer.cancel()
        session.attach(stream)
        session.record_event("reconnect")
        # A fresh page starts visible; if it is hidden it says so with `visibility`.
        session.unpause("hidden")
        session.unpause("disconnect")
        session.announce_resume()
        return session

    async def shutdown(self) -> None:
        for timer in self._abandon_timers.values():
            timer.cancel()
        self._abandon_timers.clear()
        for session in list(self.sessions.values()):
            await session.end("interrupted", "shutdown")

    async def serve(self, websocket: WebSocketLike, spec: GameSpec, player: Player) -> None:
        """Hold the conversation of one accepted WebSocket until it closes."""
        conversation = _Conversation(self, websocket, spec, player)
        await conversation.run()


class _Conversation:
    """One socket's message loop: parse, rate-limit, dispatch, answer errors."""

    def __init__(
        self, hub: PlayHub, websocket: WebSocketLike, spec: GameSpec, player: Player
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
            if session is not None and session.state != ENDED and session.stream is self.stream:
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
        if self.session is None or self.session.state == ENDED:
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
            if not isinstance(actor, HumanActor):
                raise protocol.ProtocolError("bad_state", "this episode takes no input")
            if message.id <= actor.input_id:
                raise protocol.ProtocolError(
                    "stale_input",
                    f"input id {message.id} is not above the last one ({actor.input_id})",
                )
            try:
                actor.check(message.keys, message.axes)
            except ValueError as error:
                raise protocol.ProtocolError("bad_message", f"input refused: {error}") from None
            actor.set_input(message.id, message.keys, message.axes, message.seen)
        elif isinstance(message, protocol.StartMessage):
            self._ensure_idle()
            if not self.player.consented or self.player.participant_id is None:
                raise protocol.ProtocolError(
                    "consent_required",
                    "create a participant with consent (POST /api/participants) before playing",
                )
            session = self.hub.create_session(
                self.spec,
                HumanActor(self.spec),
                seed=message.seed,
                participant_id=self.player.participant_id,
            )
            self.session = session
            session.attach(self.stream)
            session.start()
        elif isinstance(message, protocol.ResumeMessage):
            self._ensure_idle()
            self.session = self.hub.adopt(message.episode, self.player, self.stream)
        elif isinstance(message, protocol.StopMessage):
            await self._active().end("abandoned", "stop")
        elif isinstance(message, protocol.VisibilityMessage):
            session = self._active()
            if message.hidden:
                session.pause("hidden")
            else:
                session.unpause("hidden")

    def _ensure_idle(self) -> None:
        if self.session is not None and self.session.state != ENDED:
            raise protocol.ProtocolError(
                "already_playing", f"episode {self.session.episode_id} is still running"
            )
