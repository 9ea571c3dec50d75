"""The frames of a session on their way to one WebSocket connection.

A `FrameStream` is the server side of one connection. It keeps a one-slot latest frame and a
sender task driven by acks: a frame is JPEG-encoded and sent only while fewer than
`MAX_FRAMES_IN_FLIGHT` frames are unacknowledged, so a slow client gets fewer frames, never a
backlog, and the game loop never awaits a send. (Waiting for acks is what bounds the backlog: a
send to a stalled client keeps succeeding for about 140 frames before it blocks, because the
kernel's socket buffers take them.)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np

from app.play import protocol

log = logging.getLogger(__name__)

MAX_FRAMES_IN_FLIGHT = 2
JPEG_QUALITY = 80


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
