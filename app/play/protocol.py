"""The play protocol (v1): what browser, bots and server say to each other on `/ws/play/{game}`.

This module is the one place the wire format lives: parsing of client messages (with an error
code naming each problem), the server's text messages, and the 16-byte binary frame header.
docs/protocol.md documents the same contract for client authors.

Client → server messages are JSON text of at most `MAX_MESSAGE_BYTES`:

- `{"type": "start", "seed": null}`; `"assignment": "<opaque>"` (a v1 extension, optional) plays
  a study's practice game for that assignment of the caller's
- `{"type": "input", "id": 17, "keys": ["ArrowUp"], "axes": null, "seen": 1234}`
- `{"type": "ack", "seq": 1234}`
- `{"type": "resume", "episode": "<id>"}`
- `{"type": "stop"}`
- `{"type": "visibility", "hidden": true}` (a v1 extension: the tab was hidden or shown)
- `{"type": "watch", "policy": 3, "seed": null}` and `{"type": "replay", "episode": "<id>"}`
  (v1 extensions, staff only, on `/ws/watch/{game}`): watch a trained policy play, or a
  recorded episode played again; nothing is recorded

A binary frame is `HEADER` (four little-endian uint32: `seq`, `step`, `input_id`, `flags`)
followed by the JPEG bytes of the frame.

Parsing is hand-written on top of pydantic models because the protocol needs error codes
(`not_json`, `unknown_type`, `bad_message`, `unknown_key`, ...) that a client can act on, which a
generic validation error does not give.
"""

from __future__ import annotations

import json
import math
import struct
from collections import deque
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 4096
WS_MAX_SIZE = 65536
"""The server's WebSocket layer refuses (close 1009, unread) any message above this, so nobody
makes it buffer megabytes; messages between 4 KiB and this get the protocol's `too_big` error."""
MAX_MESSAGES_PER_SECOND = 200
MAX_KEYS = 16
UINT32_MAX = 2**32 - 1

CLOSE_POLICY = 1008
CLOSE_TOO_BIG = 1009

HEADER = struct.Struct("<IIII")

FLAG_PAUSED = 1
"""The game is paused (tab hidden or waiting for a reconnect); this frame repeats the last one."""
FLAG_FINAL = 2
"""The last frame of the episode."""
FLAG_RESUMED = 4
"""The first frame after a `resume`."""

Uint32 = Annotated[int, Field(ge=0, le=UINT32_MAX, strict=True)]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StartMessage(_Message):
    type: Literal["start"]
    seed: Uint32 | None = None
    assignment: Annotated[str, Field(min_length=1, max_length=64)] | None = None
    """Extension of v1: the opaque token of a study assignment of the caller's whose practice
    game this is (recorded as a practice human demo linked to it); absent: a plain game."""


class InputMessage(_Message):
    type: Literal["input"]
    id: Uint32
    keys: list[Annotated[str, Field(max_length=32)]] = Field(max_length=MAX_KEYS)
    axes: list[Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]] | None = Field(
        default=None, max_length=8
    )
    seen: Uint32


class AckMessage(_Message):
    type: Literal["ack"]
    seq: Uint32


class ResumeMessage(_Message):
    type: Literal["resume"]
    episode: Annotated[str, Field(min_length=1, max_length=64)]


class StopMessage(_Message):
    type: Literal["stop"]


class VisibilityMessage(_Message):
    """Extension of v1: the browser reports its tab hidden or visible, so the game pauses."""

    type: Literal["visibility"]
    hidden: bool = Field(strict=True)


class WatchMessage(_Message):
    """Extension of v1 (staff, `/ws/watch/{game}`): start an episode a trained policy plays."""

    type: Literal["watch"]
    policy: Annotated[int, Field(ge=1, le=2**63 - 1, strict=True)]
    seed: Uint32 | None = None


class ReplayMessage(_Message):
    """Extension of v1 (staff, `/ws/watch/{game}`): play a recorded episode again."""

    type: Literal["replay"]
    episode: Annotated[str, Field(min_length=1, max_length=64)]


ClientMessage = (
    StartMessage
    | InputMessage
    | AckMessage
    | ResumeMessage
    | StopMessage
    | VisibilityMessage
    | WatchMessage
    | ReplayMessage
)

MESSAGE_TYPES: dict[str, type[_Message]] = {
    "start": StartMessage,
    "input": InputMessage,
    "ack": AckMessage,
    "resume": ResumeMessage,
    "stop": StopMessage,
    "visibility": VisibilityMessage,
    "watch": WatchMessage,
    "replay": ReplayMessage,
}


@dataclass(frozen=True)
class ProtocolError(Exception):
    """A client message the server refuses; `close_code` is set when the socket must close."""

    code: str
    message: str
    close_code: int | None = None

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

    def to_message(self) -> dict[str, str]:
        return error_message(self.code, self.message)


def parse_client_message(raw: str | bytes, known_keys: frozenset[str]) -> ClientMessage:
    """Parse one client message; raise `ProtocolError` naming the problem.

    `known_keys` are the key names the game's key map understands; any other key in an `input`
    message is an `unknown_key` error (a typo in a bot would otherwise silently record no-ops).
    """
    if isinstance(raw, bytes):
        raise ProtocolError("binary_not_allowed", "client messages are JSON text, not binary")
    if len(raw.encode("utf-8", errors="surrogatepass")) > MAX_MESSAGE_BYTES:
        raise ProtocolError(
            "too_big", f"a message may hold at most {MAX_MESSAGE_BYTES} bytes", CLOSE_TOO_BIG
        )
    try:
        data: Any = json.loads(raw, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as error:
        raise ProtocolError("not_json", f"message is not valid JSON: {error}") from None
    if not isinstance(data, dict):
        raise ProtocolError("bad_message", "a message must be a JSON object with a 'type'")
    message_type = data.get("type")
    if not isinstance(message_type, str):
        raise ProtocolError("bad_message", "missing or non-string field 'type'")
    model = MESSAGE_TYPES.get(message_type)
    if model is None:
        raise ProtocolError(
            "unknown_type",
            f"unknown message type {message_type[:40]!r}; expected one of {sorted(MESSAGE_TYPES)}",
        )
    try:
        message = model.model_validate(data)
    except ValidationError as error:
        raise ProtocolError("bad_message", _describe(message_type, error)) from None
    if isinstance(message, InputMessage):
        unknown = sorted(set(message.keys) - known_keys)
        if unknown:
            raise ProtocolError(
                "unknown_key",
                f"unknown key(s) {unknown}; this game knows {sorted(known_keys)}",
            )
    return message  # type: ignore[return-value]


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def _describe(message_type: str, error: ValidationError) -> str:
    problems = []
    for item in error.errors()[:3]:
        field = ".".join(str(part) for part in item["loc"]) or "message"
        problems.append(f"{field}: {item['msg']}")
    return f"bad '{message_type}' message: " + "; ".join(problems)


def pack_header(seq: int, step: int, input_id: int, flags: int = 0) -> bytes:
    return HEADER.pack(seq, step, input_id, flags)


def unpack_header(frame: bytes) -> tuple[int, int, int, int]:
    """(seq, step, input_id, flags) of a binary frame; raise ValueError if it is too short."""
    if len(frame) < HEADER.size:
        raise ValueError(f"a frame starts with a {HEADER.size}-byte header; got {len(frame)} bytes")
    return HEADER.unpack_from(frame)


def dumps(message: Any) -> str:
    """A server text message as compact JSON."""
    return json.dumps(message, separators=(",", ":"))


def error_message(code: str, message: str) -> dict[str, str]:
    return {"type": "error", "code": code, "message": message}


def episode_message(
    episode_id: str, game: str, fps: int, duration_s: float, width: int, height: int, step: int
) -> dict[str, Any]:
    return {
        "type": "episode",
        "episode": episode_id,
        "game": game,
        "fps": fps,
        "duration_s": duration_s,
        "width": width,
        "height": height,
        "step": step,
    }


def hud_message(score: float, time_left: float, paused: bool | None = None) -> dict[str, Any]:
    """The HUD beside the frame; `paused` (a v1 extension) is included when given."""
    hud: dict[str, Any] = {
        "type": "hud",
        "score": _finite(score),
        "time_left": round(max(time_left, 0.0), 1),
    }
    if paused is not None:
        hud["paused"] = paused
    return hud


def end_message(episode_id: str, score: float, steps: int, status: str) -> dict[str, Any]:
    return {
        "type": "end",
        "episode": episode_id,
        "score": _finite(score),
        "steps": steps,
        "status": status,
    }


def _finite(value: float) -> float | int:
    if isinstance(value, int):
        return value
    if not math.isfinite(value):
        return 0
    return int(value) if float(value).is_integer() else round(float(value), 3)


class MessageRateLimiter:
    """Counts a connection's messages in a sliding one-second window.

    `allow(now)` is False once more than `limit` messages arrived within the last second; the
    connection is then closed with 1008, since a client that floods is not playing.
    """

    def __init__(self, limit: int = MAX_MESSAGES_PER_SECOND) -> None:
        self.limit = limit
        self._arrivals: deque[float] = deque()

    def allow(self, now: float) -> bool:
        arrivals = self._arrivals
        arrivals.append(now)
        while arrivals and arrivals[0] <= now - 1.0:
            arrivals.popleft()
        return len(arrivals) <= self.limit
