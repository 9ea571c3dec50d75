"""A Python client of the play protocol (v1), for programs that play without a browser.

    async with await PlayClient.connect("http://127.0.0.1:8000", "apple", token) as client:
        episode = await client.start(seed=7)
        await client.send_input(["ArrowRight"])
        ...

A reader task receives every message: binary frames are unpacked (header only; the JPEG is kept
only when `keep_jpeg`) and acknowledged at once, like a browser that draws instantly; text
messages wait in a queue for `next_message`. `frames` keeps `(seq, step, input_id, flags,
received_at)` of every frame, and `input_sent_at` the monotonic send time of every input id, so
a caller can measure key-to-frame latency. The benchmark (`bench/perf/stream.py`) and the tests play
through this client; `create_participant` obtains a token over HTTP.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import httpx
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from app.play import protocol


def create_participant(base_url: str, **identifiers: str) -> str:
    """A consenting participant's token, from `POST /api/participants`."""
    response = httpx.post(
        f"{base_url}/api/participants", json={"consent": True, **identifiers}, timeout=10
    )
    response.raise_for_status()
    return str(response.json()["token"])


@dataclass
class Frame:
    seq: int
    step: int
    input_id: int
    flags: int
    received_at: float
    jpeg: bytes | None = None


@dataclass
class PlayClient:
    websocket: ClientConnection
    auto_ack: bool = True
    keep_jpeg: bool = False
    frames: list[Frame] = field(default_factory=list)
    input_sent_at: dict[int, float] = field(default_factory=dict)
    close_code: int | None = None
    _texts: asyncio.Queue[dict[str, Any]] = field(default_factory=asyncio.Queue)
    _reader: asyncio.Task[None] | None = None
    _next_input_id: int = 1

    @classmethod
    async def connect(
        cls, base_url: str, game: str, token: str | None = None, **options: Any
    ) -> PlayClient:
        url = base_url.replace("http://", "ws://").replace("https://", "wss://")
        url = f"{url}/ws/play/{game}" + (f"?token={token}" if token else "")
        websocket = await connect(url, compression=None, max_size=2**22, open_timeout=20)
        client = cls(websocket, **options)
        client._reader = asyncio.create_task(client._read())
        return client

    async def __aenter__(self) -> PlayClient:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def close(self) -> None:
        with contextlib.suppress(Exception):
            await self.websocket.close()
        if self._reader is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._reader

    async def abort(self) -> None:
        """Drop the TCP connection without a closing handshake (a network cut)."""
        self.websocket.transport.abort()
        if self._reader is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._reader

    @property
    def seen_seq(self) -> int:
        return self.frames[-1].seq if self.frames else 0

    async def send(self, message: dict[str, Any] | str | bytes) -> None:
        await self.websocket.send(message if isinstance(message, str | bytes) else _dumps(message))

    async def start(self, seed: int | None = None, timeout: float = 10.0) -> dict[str, Any]:
        await self.send({"type": "start", "seed": seed})
        return await self.next_message("episode", timeout)

    async def resume(self, episode_id: str, timeout: float = 10.0) -> dict[str, Any]:
        await self.send({"type": "resume", "episode": episode_id})
        return await self.next_message(("episode", "error"), timeout)

    async def send_input(
        self, keys: Sequence[str], axes: Sequence[float] | None = None, input_id: int | None = None
    ) -> int:
        input_id = input_id if input_id is not None else self._next_input_id
        self._next_input_id = input_id + 1
        self.input_sent_at[input_id] = time.monotonic()
        await self.send(
            {
                "type": "input",
                "id": input_id,
                "keys": list(keys),
                "axes": list(axes) if axes is not None else None,
                "seen": self.seen_seq,
            }
        )
        return input_id

    async def next_message(
        self, types: str | Sequence[str] | None = None, timeout: float = 10.0
    ) -> dict[str, Any]:
        """The next text message (of one of `types`, skipping others); TimeoutError if none."""
        wanted = (types,) if isinstance(types, str) else types
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no {wanted or 'text'} message within {timeout} s")
            message = await asyncio.wait_for(self._texts.get(), remaining)
            if message.get("type") == "closed" or wanted is None or message["type"] in wanted:
                return message

    def pending_messages(self) -> list[dict[str, Any]]:
        """Every text message received and not yet taken, oldest first."""
        messages = []
        while not self._texts.empty():
            messages.append(self._texts.get_nowait())
        return messages

    async def wait_closed(self, timeout: float = 10.0) -> int | None:
        """Wait for the server to close the socket; its close code."""
        if self._reader is not None:
            await asyncio.wait_for(asyncio.shield(self._reader), timeout)
        return self.close_code

    async def _read(self) -> None:
        try:
            async for data in self.websocket:
                if isinstance(data, bytes):
                    seq, step, input_id, flags = protocol.unpack_header(data)
                    jpeg = data[protocol.HEADER.size :] if self.keep_jpeg else None
                    self.frames.append(Frame(seq, step, input_id, flags, time.monotonic(), jpeg))
                    if self.auto_ack:
                        await self.websocket.send(_dumps({"type": "ack", "seq": seq}))
                else:
                    self._texts.put_nowait(json.loads(data))
        except ConnectionClosed:
            pass
        finally:
            self.close_code = self.websocket.close_code
            self._texts.put_nowait({"type": "closed", "code": self.close_code})


def _dumps(message: dict[str, Any]) -> str:
    return json.dumps(message, separators=(",", ":"))
