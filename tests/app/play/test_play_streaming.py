"""The play session on its own: the game loop, the ack-driven frame sender, actors, pauses.

These tests run sessions on `FastClock` (ticks as fast as the CPU allows) with an in-memory
sink, so they check behaviour (what is stepped, sent and recorded), never speed.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import cv2
import numpy as np
import pytest

from app.play import protocol
from app.play.actors import BotActor, HumanActor
from app.play.episode import EpisodeEnd, EpisodeStart, StepRecord
from app.play.frames import MAX_FRAMES_IN_FLIGHT, FrameStream
from app.play.session import MAX_TICKS_BEHIND, FastClock, PlaySession
from games import GAMES

APPLE = GAMES["apple"]


class MemorySink:
    def __init__(self) -> None:
        self.starts: list[EpisodeStart] = []
        self.steps: list[StepRecord] = []
        self.events: list[tuple[str, int, dict[str, Any]]] = []
        self.ends: list[EpisodeEnd] = []

    def start_episode(self, start: EpisodeStart) -> None:
        self.starts.append(start)

    def append_step(self, episode_id: str, step: StepRecord) -> None:
        self.steps.append(step)

    def add_event(self, episode_id: str, kind: str, step: int, detail: dict[str, Any]) -> None:
        self.events.append((kind, step, detail))

    def finish_episode(self, end: EpisodeEnd) -> None:
        self.ends.append(end)


class RecordingConnection:
    """Keeps what is sent; `stall` makes every binary send hang forever (a frozen client)."""

    def __init__(self, stall: bool = False) -> None:
        self.stall = stall
        self.texts: list[dict[str, Any]] = []
        self.frames: list[tuple[int, int, int, int]] = []
        self.jpegs: list[bytes] = []

    async def send_text(self, data: str) -> None:
        self.texts.append(json.loads(data))

    async def send_bytes(self, data: bytes) -> None:
        self.frames.append(protocol.unpack_header(data))
        self.jpegs.append(data[protocol.HEADER.size :])
        if self.stall:
            await asyncio.Event().wait()


async def settle() -> None:
    for _ in range(20):
        await asyncio.sleep(0)


def run(coroutine: Any) -> Any:
    return asyncio.run(coroutine)


def test_a_bot_session_records_every_step_with_n_plus_one_observations() -> None:
    async def scenario() -> MemorySink:
        sink = MemorySink()
        session = PlaySession(
            APPLE, BotActor(APPLE, "humanlike", seed=5), sink, seed=5, clock=FastClock()
        )
        session.start()
        await asyncio.wait_for(session.done.wait(), 30)
        return sink

    sink = run(scenario())
    steps_expected = round(APPLE.fps * APPLE.duration_s)
    assert [step.index for step in sink.steps] == list(range(steps_expected))
    assert sink.starts[0].source == "bot" and sink.starts[0].source_name == "humanlike"
    (end,) = sink.ends
    assert (end.status, end.steps) == ("completed", steps_expected)
    assert end.score == sum(step.reward for step in sink.steps) > 0
    assert sink.steps[-1].truncated and not any(step.truncated for step in sink.steps[:-1])
    # Observation i is what action i was taken in: observation 0 is the reset observation.
    np.testing.assert_array_equal(sink.steps[0].observation, sink.starts[0].observation)
    assert not np.array_equal(sink.steps[-1].observation, end.final_observation)


def test_a_stalled_client_never_slows_the_game_and_gets_at_most_two_frames() -> None:
    async def scenario() -> tuple[MemorySink, RecordingConnection]:
        sink = MemorySink()
        connection = RecordingConnection(stall=True)
        stream = FrameStream(connection)
        session = PlaySession(APPLE, HumanActor(APPLE), sink, seed=1, clock=FastClock())
        session.attach(stream)
        session.start()
        await asyncio.wait_for(session.done.wait(), 30)
        await settle()
        await stream.close()
        return sink, connection

    sink, connection = run(scenario())
    assert len(sink.steps) == round(APPLE.fps * APPLE.duration_s)
    assert sink.ends[0].status == "completed"
    assert len(connection.frames) == 1  # the first send never returned: no second one started


def test_without_acks_at_most_two_frames_are_in_flight_and_an_ack_sends_the_newest() -> None:
    async def scenario() -> tuple[RecordingConnection, list[int]]:
        connection = RecordingConnection()
        stream = FrameStream(connection)
        frame = np.zeros((8, 8, 3), dtype=np.uint8)
        for seq in range(1, 11):
            stream.offer(seq, seq, 0, 0, frame)
            await settle()
        sent_before_ack = [header[0] for header in connection.frames]
        assert stream.ack(sent_before_ack[-1])
        await settle()
        assert not stream.ack(999), "an ack of a frame never sent is refused"
        await stream.close()
        return connection, sent_before_ack

    connection, sent_before_ack = run(scenario())
    assert sent_before_ack == [1, 2]
    assert len(sent_before_ack) == MAX_FRAMES_IN_FLIGHT
    assert [header[0] for header in connection.frames] == [1, 2, 10]


@pytest.mark.parametrize(
    ("keys", "expected_action"),
    [((), 4), (("ArrowRight",), 5), (("ArrowDown",), 7), (("ArrowRight", "ArrowDown"), 8)],
)
def test_held_keys_go_through_the_key_map_and_carry_the_latency_stamp(
    keys: tuple[str, ...], expected_action: int
) -> None:
    async def scenario() -> MemorySink:
        sink = MemorySink()
        actor = HumanActor(APPLE)
        session = PlaySession(APPLE, actor, sink, seed=2, clock=FastClock())
        actor.set_input(7, keys, None, seen=3)
        session.start()
        await asyncio.wait_for(session.done.wait(), 30)
        return sink

    sink = run(scenario())
    first = sink.steps[0]
    assert (first.action, first.input_id, first.seen_seq) == (expected_action, 7, 3)
    assert first.info["keys"] == sorted(keys)


def test_a_paused_session_takes_no_steps_and_the_pause_is_recorded() -> None:
    async def scenario() -> tuple[MemorySink, int, int]:
        sink = MemorySink()
        session = PlaySession(APPLE, HumanActor(APPLE), sink, seed=3, clock=FastClock())
        session.start()
        for _ in range(10):
            await asyncio.sleep(0)
        session.pause("hidden")
        paused_at = len(sink.steps)
        for _ in range(200):
            await asyncio.sleep(0)
        still = len(sink.steps)
        session.unpause("hidden")
        await asyncio.wait_for(session.done.wait(), 30)
        return sink, paused_at, still

    sink, paused_at, still = run(scenario())
    assert 0 < paused_at == still
    assert [kind for kind, _, _ in sink.events] == ["pause", "resume"]
    assert sink.events[0][1] == paused_at
    assert len(sink.steps) == round(APPLE.fps * APPLE.duration_s)


def test_an_unknown_bot_is_refused_naming_the_known_ones() -> None:
    with pytest.raises(ValueError, match="humanlike"):
        BotActor(APPLE, "nobody")


@pytest.mark.parametrize("game", sorted(GAMES))
def test_every_game_streams_decodable_jpeg_frames_and_records_its_steps(game: str) -> None:
    spec = GAMES[game]

    async def scenario() -> tuple[MemorySink, RecordingConnection, PlaySession]:
        sink = MemorySink()
        connection = RecordingConnection()
        stream = FrameStream(connection)
        session = PlaySession(spec, HumanActor(spec), sink, seed=1, clock=FastClock())
        session.attach(stream)
        session.start()
        while len(connection.frames) < 20:
            await asyncio.sleep(0)
            if connection.frames:
                stream.ack(connection.frames[-1][0])
        await session.end("abandoned", "stop")
        await stream.flush()
        await stream.close()
        return sink, connection, session

    sink, connection, session = run(scenario())
    assert connection.texts[0]["type"] == "episode"
    assert (connection.texts[0]["width"], connection.texts[0]["height"]) == (
        session.width,
        session.height,
    )
    assert connection.texts[-1]["type"] == "end" and connection.texts[-1]["status"] == "abandoned"
    frame = cv2.imdecode(np.frombuffer(connection.jpegs[-1], np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (session.height, session.width, 3)
    assert [header[0] for header in connection.frames] == sorted({h[0] for h in connection.frames})
    assert len(sink.steps) == sink.ends[0].steps >= connection.frames[-1][1]


class ManualClock(FastClock):
    """Time that passes only when the game loop sleeps, or when a test stalls it."""

    def stall(self, seconds: float) -> None:
        self._now += seconds


class StallingSink(MemorySink):
    """Notes the clock time of every step and of the end; step `at` takes `stall_s` (a CPU
    that froze while the step was recorded)."""

    def __init__(self, clock: ManualClock, at: int, stall_s: float) -> None:
        super().__init__()
        self.clock, self.at, self.stall_s = clock, at, stall_s
        self.step_times: list[float] = []
        self.end_time = -1.0

    def append_step(self, episode_id: str, step: StepRecord) -> None:
        super().append_step(episode_id, step)
        self.step_times.append(self.clock.now())
        if step.index == self.at:
            self.clock.stall(self.stall_s)

    def finish_episode(self, end: EpisodeEnd) -> None:
        super().finish_episode(end)
        self.end_time = self.clock.now()


def _stalled_episode(stall_ticks: float) -> tuple[StallingSink, float]:
    period = 1.0 / APPLE.fps

    async def scenario() -> StallingSink:
        clock = ManualClock()
        sink = StallingSink(clock, at=100, stall_s=stall_ticks * period)
        session = PlaySession(APPLE, HumanActor(APPLE), sink, seed=6, clock=clock)
        session.start()
        await asyncio.wait_for(session.done.wait(), 30)
        return sink

    return run(scenario()), period


def test_a_loop_a_little_late_catches_up_in_a_burst() -> None:
    # Late by less than MAX_TICKS_BEHIND ticks: the lost ticks are stepped at once, and the
    # episode ends on time.
    sink, period = _stalled_episode(MAX_TICKS_BEHIND - 0.5)
    steps = round(APPLE.fps * APPLE.duration_s)
    assert len(sink.steps) == steps
    assert sink.step_times[0] == pytest.approx(period)
    assert sink.end_time == pytest.approx(steps * period)
    # Step 100 ended at tick 101 + 4.5: the ticks due at 102..105 are stepped at that moment.
    burst = [t for t in sink.step_times[101:] if t == pytest.approx(sink.step_times[101])]
    assert len(burst) == MAX_TICKS_BEHIND - 1
    assert sink.step_times[101] == pytest.approx((101 + MAX_TICKS_BEHIND - 0.5) * period)


def test_a_loop_far_behind_after_a_stall_drops_the_lost_time() -> None:
    # Late by more than MAX_TICKS_BEHIND ticks: no burst of steps the player never saw; the
    # loop starts afresh from now and the episode ends that much later.
    stall_ticks = MAX_TICKS_BEHIND + 1.5
    sink, period = _stalled_episode(stall_ticks)
    steps = round(APPLE.fps * APPLE.duration_s)
    assert len(sink.steps) == steps
    after = np.diff(sink.step_times[101:])
    np.testing.assert_allclose(after, period, rtol=1e-6)
    assert sink.step_times[101] == pytest.approx(101 * period + stall_ticks * period)
    assert sink.end_time == pytest.approx((steps - 1) * period + stall_ticks * period)
