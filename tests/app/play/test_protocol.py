"""Parsing of play protocol v1 client messages, the frame header and the rate limiter."""

from __future__ import annotations

import json

import pytest

from app.play import protocol
from app.play.protocol import ProtocolError, parse_client_message

KEYS = frozenset({"ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"})


def parse(message: object) -> protocol.ClientMessage:
    raw = message if isinstance(message, str | bytes) else json.dumps(message)
    return parse_client_message(raw, KEYS)


def refusal(message: object) -> ProtocolError:
    with pytest.raises(ProtocolError) as caught:
        parse(message)
    return caught.value


def test_each_message_type_parses_to_its_model() -> None:
    assert parse({"type": "start", "seed": None}) == protocol.StartMessage(type="start")
    assert parse({"type": "start", "seed": 7}).seed == 7  # type: ignore[union-attr]
    message = parse(
        {"type": "input", "id": 17, "keys": ["ArrowUp", "ArrowLeft"], "axes": None, "seen": 1234}
    )
    assert isinstance(message, protocol.InputMessage)
    assert (message.id, message.keys, message.seen) == (17, ["ArrowUp", "ArrowLeft"], 1234)
    assert parse({"type": "ack", "seq": 3}) == protocol.AckMessage(type="ack", seq=3)
    assert parse({"type": "resume", "episode": "abc"}).episode == "abc"  # type: ignore[union-attr]
    assert isinstance(parse({"type": "stop"}), protocol.StopMessage)
    assert parse({"type": "visibility", "hidden": True}).hidden is True  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("message", "code", "needle"),
    [
        ("{not json", "not_json", "JSON"),
        ("NaN", "not_json", "NaN"),
        ("[1, 2]", "bad_message", "JSON object"),
        ({"seq": 1}, "bad_message", "'type'"),
        ({"type": 5}, "bad_message", "'type'"),
        ({"type": "jump"}, "unknown_type", "'jump'"),
        ({"type": "ack"}, "bad_message", "seq"),
        ({"type": "ack", "seq": "3"}, "bad_message", "seq"),
        ({"type": "ack", "seq": -1}, "bad_message", "seq"),
        ({"type": "ack", "seq": 2**32}, "bad_message", "seq"),
        ({"type": "ack", "seq": 1.5}, "bad_message", "seq"),
        ({"type": "ack", "seq": True}, "bad_message", "seq"),
        ({"type": "ack", "seq": 1, "extra": 0}, "bad_message", "extra"),
        ({"type": "input", "id": 1, "keys": "ArrowUp", "seen": 0}, "bad_message", "keys"),
        ({"type": "input", "id": 1, "keys": [], "axes": [2.0], "seen": 0}, "bad_message", "axes"),
        ({"type": "input", "id": 1, "keys": []}, "bad_message", "seen"),
        ({"type": "input", "id": 1, "keys": ["Space"], "seen": 0}, "unknown_key", "Space"),
        ({"type": "resume", "episode": ""}, "bad_message", "episode"),
        ({"type": "visibility", "hidden": "yes"}, "bad_message", "hidden"),
        (b"\x00\x01", "binary_not_allowed", "binary"),
    ],
)
def test_bad_messages_are_refused_with_a_code_naming_the_problem(
    message: object, code: str, needle: str
) -> None:
    error = refusal(message)
    assert error.code == code
    assert needle in error.message
    assert error.close_code is None
    assert error.to_message() == {"type": "error", "code": code, "message": error.message}


def test_a_message_over_4_kib_is_fatal_with_1009() -> None:
    padding = "x" * protocol.MAX_MESSAGE_BYTES
    error = refusal(json.dumps({"type": "stop", "pad": padding}))
    assert (error.code, error.close_code) == ("too_big", protocol.CLOSE_TOO_BIG)
    # The limit counts UTF-8 bytes, not characters.
    error = refusal('"' + "é" * (protocol.MAX_MESSAGE_BYTES // 2) + '"')
    assert error.code == "too_big"


def test_frame_header_round_trips_little_endian() -> None:
    header = protocol.pack_header(1234, 900, 17, protocol.FLAG_FINAL)
    assert len(header) == 16
    assert header[:4] == (1234).to_bytes(4, "little")
    assert protocol.unpack_header(header + b"jpeg") == (1234, 900, 17, protocol.FLAG_FINAL)
    with pytest.raises(ValueError, match="16-byte header"):
        protocol.unpack_header(b"short")


def test_rate_limiter_allows_200_per_second_and_refuses_the_201st() -> None:
    limiter = protocol.MessageRateLimiter()
    assert all(limiter.allow(10.0 + i * 0.004) for i in range(200))
    assert not limiter.allow(10.0 + 200 * 0.004)
    # A second later the window has emptied.
    assert limiter.allow(12.0)


def test_server_messages_are_plain_json() -> None:
    assert json.loads(protocol.dumps(protocol.hud_message(3, 12.34))) == {
        "type": "hud",
        "score": 3,
        "time_left": 12.3,
    }
    end = protocol.end_message("e1", 19.0, 900, "completed")
    assert end == {"type": "end", "episode": "e1", "score": 19, "steps": 900, "status": "completed"}


def test_the_size_limit_is_inclusive_and_counts_utf8_bytes() -> None:
    padding = protocol.MAX_MESSAGE_BYTES - len('{"type":"stop","x":""}')
    exactly = '{"type":"stop","x":"' + "a" * padding + '"}'
    assert len(exactly.encode()) == protocol.MAX_MESSAGE_BYTES
    assert refusal(exactly).code == "bad_message"  # read (an unknown field), not too big
    one_more = '{"type":"stop","x":"' + "a" * (padding + 1) + '"}'
    assert (refusal(one_more).code, refusal(one_more).close_code) == ("too_big", 1009)
    assert "4096 bytes" in refusal(one_more).message
    wide = '{"type":"stop","x":"' + "é" * (padding // 2 + 1) + '"}'  # 2 bytes a character
    assert len(wide) < protocol.MAX_MESSAGE_BYTES < len(wide.encode())
    assert refusal(wide).code == "too_big"


def test_a_refusal_names_the_message_type_and_field() -> None:
    error = refusal({"type": "input", "id": "1", "keys": [], "seen": 0})
    assert error.message.startswith("bad 'input' message: id: ")
    assert error.to_message() == {"type": "error", "code": "bad_message", "message": error.message}
    assert str(error) == f"bad_message: {error.message}"
    assert refusal({"type": "x" * 100}).message.startswith(f"unknown message type {'x' * 40!r};")
    assert "JSON object" in refusal([1]).message and "'type'" in refusal({"type": 3}).message
    assert "not binary" in refusal(b"\x00").message


def test_a_header_needs_all_16_bytes() -> None:
    frame = protocol.pack_header(1, 2, 3, 4)
    assert len(frame) == protocol.HEADER.size == 16
    assert protocol.unpack_header(frame) == (1, 2, 3, 4)
    assert protocol.pack_header(5, 6, 7) == protocol.HEADER.pack(5, 6, 7, 0)
    with pytest.raises(ValueError, match="16-byte header; got 15 bytes"):
        protocol.unpack_header(frame[:15])


def test_the_rate_window_is_one_second_exactly() -> None:
    limiter = protocol.MessageRateLimiter(limit=2)
    assert limiter.allow(10.0) and limiter.allow(10.5)
    assert not limiter.allow(10.9)  # three within one second
    # At 11.0 the arrival of 10.0 is a full second old and no longer counts.
    limiter = protocol.MessageRateLimiter(limit=2)
    assert limiter.allow(10.0) and limiter.allow(10.5) and limiter.allow(11.0)


def test_server_messages_carry_every_field_compactly() -> None:
    episode = protocol.episode_message("e1", "apple", 30, 30.0, 160, 210, 7)
    assert episode == {
        "type": "episode",
        "episode": "e1",
        "game": "apple",
        "fps": 30,
        "duration_s": 30.0,
        "width": 160,
        "height": 210,
        "step": 7,
    }
    assert protocol.dumps({"a": 1, "b": [1, 2]}) == '{"a":1,"b":[1,2]}'
    assert protocol.hud_message(2.0, 12.34) == {"type": "hud", "score": 2, "time_left": 12.3}
    assert protocol.hud_message(1.23456, -1.0, paused=False) == {
        "type": "hud",
        "score": 1.235,
        "time_left": 0.0,
        "paused": False,
    }
    assert protocol.hud_message(float("nan"), 1.0)["score"] == 0
    assert protocol.hud_message(float("inf"), 1.0)["score"] == 0
    assert protocol.end_message("e1", 3, 900, "completed") == {
        "type": "end",
        "episode": "e1",
        "score": 3,
        "steps": 900,
        "status": "completed",
    }
    assert isinstance(protocol.end_message("e1", 3.0, 1, "completed")["score"], int)
