"""The play session: one episode of one game that ticks in real time, streams its frames and
records every step.

A `PlaySession`'s game loop runs on its own asyncio task at the game's tick rate
(`GameSpec.fps`) whatever the network does: each tick asks the session's `Actor` for an action,
steps the env, hands the step to the `EpisodeSink` (which never blocks: the recorder queues for
a writer thread) and offers the rendered frame to the attached `FrameStream`, if any.

A session pauses when its tab is hidden or its socket drops, and resumes where it stopped. The
clock decides how time passes: `RealTimeClock` for people, `FastClock` for bots recorded
in-process.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import time
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from app.models import EpisodeStatus
from app.play import protocol
from app.play.actors import Actor, env_action
from app.play.episode import (
    EpisodeEnd,
    EpisodeHistory,
    EpisodeSink,
    EpisodeStart,
    SessionState,
    StepRecord,
)
from app.play.frames import FrameStream
from games import GameSpec

log = logging.getLogger(__name__)

HUD_PER_SECOND = 4
MAX_TICKS_BEHIND = 5
"""A loop more than this many ticks late (an overloaded CPU) drops the lost time instead of
stepping in a burst: a burst of steps the player never saw would make poor demonstrations."""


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
        assignment_id: int | None = None,
        clock: Clock | None = None,
        on_end: Callable[[PlaySession], Awaitable[None] | None] | None = None,
        episode_id: str | None = None,
    ) -> None:
        self.spec = spec
        self.actor = actor
        self.sink = sink
        self.seed = seed if seed is not None else secrets.randbelow(2**31)
        self.participant_id = participant_id
        self.assignment_id = assignment_id
        """The study assignment whose practice game this is, if any."""
        self.clock = clock or RealTimeClock()
        self.on_end = on_end
        self.episode_id = episode_id or str(uuid.uuid4())
        """New for a new episode; a recorded one's for an episode rebuilt by `replay`."""
        self.env = spec.make_play_env()
        self.max_steps = round(spec.fps * spec.duration_s)
        self.step_index = 0
        self.seq = 0
        self.state = SessionState.PAUSED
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
                assignment_id=self.assignment_id,
            )
        )
        self.state = SessionState.RUNNING
        self._unpaused.set()
        self._announce()
        self._task = asyncio.create_task(self._run(), name=f"game-{self.episode_id[:8]}")

    def replay(self, history: EpisodeHistory) -> None:
        """Rebuild a recorded, unfinished episode at its first unstored step: reset with its
        seed, step its stored actions (no frames, nothing recorded), and check the replay
        against the stored rewards and the stored observation of the last step; ValueError
        where it differs (then the episode cannot go on here). CPU only: callers run it off
        the event loop. `continue_rebuilt` then starts the clock."""
        observation, info = self.env.reset(seed=self.seed)
        last = len(history.actions) - 1
        for index, (action, stored_reward) in enumerate(
            zip(history.actions, history.rewards, strict=True)
        ):
            if index == last and history.last_observation is not None:
                if not np.array_equal(np.asarray(observation), history.last_observation):
                    raise ValueError(f"step {index}: the replayed observation differs")
            observation, reward, terminated, truncated, info = self.env.step(env_action(action))
            if float(reward) != stored_reward:
                raise ValueError(
                    f"step {index}: the replayed reward {float(reward)} differs from the stored "
                    f"{stored_reward}"
                )
            if (terminated or truncated) and index != last:
                raise ValueError(f"step {index}: the replay ended before the stored steps")
            self._scores.rewards.append(float(reward))
            self._scores.infos.append(
                {key: _jsonable(info[key]) for key in self.spec.info_keys if key in info}
            )
        self.step_index = len(history.actions)
        self.seq = history.first_seq
        self._observation, self._info = observation, dict(info)
        self.actor.reset(observation, info)
        if history.last_input_id and self.actor.takes_input:
            # The client keeps counting its input ids; ids up to the stored one are stale.
            self.actor.apply_input(history.last_input_id, (), None, 0)
        self._last_input_id = history.last_input_id
        rgb = self._render()
        self.height, self.width = rgb.shape[:2]

    def continue_rebuilt(self) -> None:
        """Start ticking an episode rebuilt by `replay` (attach its stream first): `episode`
        with where it stands, a frame flagged `RESUMED`, then the game loop."""
        self.state = SessionState.RUNNING
        self._unpaused.set()
        self.announce_resume()
        self._task = asyncio.create_task(self._run(), name=f"game-{self.episode_id[:8]}")

    def attach(self, stream: FrameStream) -> None:
        self.stream = stream
        stream.reset_acks()

    def detach(self) -> None:
        self.stream = None
        self.actor.release_all()

    def announce_resume(self) -> None:
        """Tell a reconnected client where the episode stands, with the current frame."""
        self._announce(protocol.FLAG_RESUMED | self._pause_flag())

    def pause(self, reason: str) -> None:
        if self.state == SessionState.ENDED or reason in self.pause_reasons:
            return
        self.pause_reasons.add(reason)
        self.sink.add_event(self.episode_id, "pause", self.step_index, {"reason": reason})
        self.state = SessionState.PAUSED
        self._unpaused.clear()
        self._send_hud()

    def unpause(self, reason: str) -> None:
        if self.state == SessionState.ENDED or reason not in self.pause_reasons:
            return
        self.pause_reasons.discard(reason)
        self.sink.add_event(self.episode_id, "resume", self.step_index, {"reason": reason})
        if not self.pause_reasons:
            self.state = SessionState.RUNNING
            self._unpaused.set()
            self._send_hud()

    def record_event(self, kind: str, detail: dict[str, Any] | None = None) -> None:
        self.sink.add_event(self.episode_id, kind, self.step_index, detail or {})

    async def end(self, status: EpisodeStatus, ended_by: str) -> None:
        """End the episode early with `status`; `ended_by` (stop, disconnect, shutdown) is kept
        in the episode's flags so that early endings stay told apart."""
        if self.state == SessionState.ENDED:
            return
        if self._task is not None and self._task is not asyncio.current_task():
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await self._finish(EpisodeStatus(status), {"ended_by": ended_by})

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
                if self.state == SessionState.PAUSED:
                    await self._unpaused.wait()
                    next_tick = self.clock.now() + period
                    continue
                await self.clock.sleep_until(next_tick)
                if self.state != SessionState.RUNNING:
                    continue
                if self.actor.exhausted:  # a replay past its last recorded action
                    await self._finish(EpisodeStatus.COMPLETED, {"ended_by": "actor_exhausted"})
                    return
                finished = self._tick()
                if finished:
                    await self._finish(EpisodeStatus.COMPLETED)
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
            await self._finish(EpisodeStatus.INTERRUPTED, {"ended_by": "error"})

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

    async def _finish(self, status: EpisodeStatus, flags: dict[str, Any] | None = None) -> None:
        if self.state == SessionState.ENDED:
            return
        self.state = SessionState.ENDED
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
        return protocol.FLAG_PAUSED if self.state == SessionState.PAUSED else 0

    def _offer(self, rgb: np.ndarray, flags: int = 0) -> None:
        self.seq += 1
        if self.stream is not None:
            self.stream.offer(self.seq, self.step_index, self._last_input_id, flags, rgb)

    def _announce(self, flags: int = 0) -> None:
        if self.stream is None or self.state == SessionState.ENDED:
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
            paused = self.state == SessionState.PAUSED
            self.stream.send_hud(protocol.hud_message(self.score, self.time_left, paused))


def _jsonable(value: Any) -> Any:
    """Env actions and info values (numpy scalars and arrays) as plain JSON values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    return value
