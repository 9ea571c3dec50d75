"""Thousands of random and malformed messages on the play socket, while another session plays.

Every bad message must get an `error` whose code names its problem; a message over 4 KiB closes
the socket with 1009, a flood of more than 200 messages a second and too many bad messages with
1008. The server never crashes, and the session playing beside the fuzzers keeps every step.
"""

from __future__ import annotations

import asyncio
import json
import random
import string
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import text

from app.play import protocol
from app.play.client import PlayClient, create_participant
from tests.conftest import LiveServer, start_server

FUZZ_CONNECTIONS = 4
MESSAGES_PER_CONNECTION = 40
ROUNDS = 19
"""4 connections × 19 rounds × 40 messages = 3,040 fuzzed messages."""

Generator = Callable[[random.Random], tuple[str | bytes, set[str]]]


def _word(rng: random.Random, length: int = 8) -> str:
    return "".join(rng.choice(string.ascii_letters) for _ in range(length))


def _random_value(rng: random.Random, depth: int = 0) -> Any:
    kind = rng.randrange(7 if depth < 3 else 5)
    if kind == 0:
        return None
    if kind == 1:
        return rng.choice([True, False])
    if kind == 2:
        return rng.choice([0, -1, 2**32, 2**64, rng.randrange(-(10**6), 10**6)])
    if kind == 3:
        return rng.uniform(-1e9, 1e9)
    if kind == 4:
        return _word(rng, rng.randrange(0, 12))
    if kind == 5:
        return [_random_value(rng, depth + 1) for _ in range(rng.randrange(4))]
    return {_word(rng, 4): _random_value(rng, depth + 1) for _ in range(rng.randrange(4))}


def not_json(rng: random.Random) -> tuple[str, set[str]]:
    valid = json.dumps({"type": "ack", "seq": rng.randrange(100)})
    return rng.choice(["{" + _word(rng), valid[: rng.randrange(1, len(valid) - 1)], "NaN"]), {
        "not_json"
    }


def not_an_object(rng: random.Random) -> tuple[str, set[str]]:
    return json.dumps(rng.choice([[1, 2], "start", 17, None, True])), {"bad_message"}


def unknown_type(rng: random.Random) -> tuple[str, set[str]]:
    return json.dumps({"type": "x" + _word(rng), "seq": 1}), {"unknown_type"}


def wrong_fields(rng: random.Random) -> tuple[str, set[str]]:
    message_type = rng.choice(["start", "input", "ack", "resume", "visibility"])
    fields: dict[str, Any] = {"type": message_type}
    broken = {
        "start": {"seed": rng.choice(["7", -3, 1.5, [1]])},
        "input": rng.choice(
            [
                {"id": "1", "keys": [], "seen": 0},
                {"id": 1, "keys": "ArrowUp", "seen": 0},
                {"id": 1, "keys": []},
                {"id": 1, "keys": [], "seen": 0, "axes": [3.0]},
                {"id": 1, "keys": [], "seen": 0, "extra": 1},
            ]
        ),
        "ack": rng.choice([{}, {"seq": "1"}, {"seq": -1}, {"seq": 2**40}]),
        "resume": rng.choice([{}, {"episode": ""}, {"episode": 5}]),
        "visibility": rng.choice([{}, {"hidden": "no"}, {"hidden": 1}]),
    }[message_type]
    fields.update(broken)
    return json.dumps(fields), {"bad_message"}


def unknown_key(rng: random.Random) -> tuple[str, set[str]]:
    keys = ["ArrowUp", "Key" + _word(rng, 3)]
    return json.dumps({"type": "input", "id": 1, "keys": keys, "seen": 0}), {"unknown_key"}


def valid_out_of_place(rng: random.Random) -> tuple[str, set[str]]:
    # Valid messages on a socket without consent or episode: each still gets its error.
    return rng.choice(
        [
            (json.dumps({"type": "start", "seed": None}), {"consent_required"}),
            (json.dumps({"type": "input", "id": 3, "keys": [], "seen": 0}), {"no_episode"}),
            (json.dumps({"type": "ack", "seq": 5}), {"bad_ack"}),
            (json.dumps({"type": "resume", "episode": _word(rng)}), {"unknown_episode"}),
            (json.dumps({"type": "stop"}), {"no_episode"}),
        ]
    )


def binary(rng: random.Random) -> tuple[bytes, set[str]]:
    return rng.randbytes(rng.randrange(1, 64)), {"binary_not_allowed"}


def random_json(rng: random.Random) -> tuple[str, set[str]]:
    value = _random_value(rng)
    if isinstance(value, dict) and rng.random() < 0.7:
        value["type"] = rng.choice([*protocol.MESSAGE_TYPES, _word(rng)])
    return json.dumps(value), ANY_NON_FATAL


ANY_NON_FATAL = {
    "not_json",
    "bad_message",
    "unknown_type",
    "unknown_key",
    "consent_required",
    "no_episode",
    "bad_ack",
    "unknown_episode",
    "binary_not_allowed",
}
GENERATORS: list[Generator] = [
    not_json,
    not_an_object,
    unknown_type,
    wrong_fields,
    unknown_key,
    valid_out_of_place,
    binary,
    random_json,
]


async def fuzz_connection(base_url: str, seed: int) -> Counter[str]:
    """Rounds of bad messages, each answered by one error of the expected code."""
    rng = random.Random(seed)
    codes: Counter[str] = Counter()
    for _ in range(ROUNDS):
        async with await PlayClient.connect(base_url, "apple") as client:
            for _ in range(MESSAGES_PER_CONNECTION):
                message, expected = rng.choice(GENERATORS)(rng)
                await client.send(message)
                reply = await client.next_message("error", timeout=10)
                assert reply["code"] in expected, (message, reply)
                assert reply["message"], reply
                codes[reply["code"]] += 1
    return codes


async def fatal_cases(base_url: str, token: str) -> dict[str, tuple[str, int | None]]:
    results: dict[str, tuple[str, int | None]] = {}

    async with await PlayClient.connect(base_url, "apple") as client:
        await client.send(json.dumps({"type": "stop", "pad": "x" * 5000}))
        reply = await client.next_message("error")
        results["too_big"] = (reply["code"], await client.wait_closed())

    async with await PlayClient.connect(base_url, "apple") as client:
        await client.send(json.dumps({"type": "stop", "pad": "x" * 2 * protocol.WS_MAX_SIZE}))
        results["huge"] = ("", await client.wait_closed())

    async with await PlayClient.connect(base_url, "apple", token) as client:
        await client.start(seed=1)
        for _ in range(250):
            await client.send({"type": "visibility", "hidden": False})
        reply = await client.next_message("error")
        results["flood"] = (reply["code"], await client.wait_closed())

    async with await PlayClient.connect(base_url, "apple") as client:
        for _ in range(60):
            await client.send("garbage")
        codes = []
        while True:
            reply = await client.next_message(("error", "closed"))
            if reply["type"] == "closed":
                break
            codes.append(reply["code"])
        results["too_many_errors"] = (codes[-1], client.close_code)
    return results


async def play_beside(base_url: str, token: str, done: asyncio.Event) -> dict[str, Any]:
    async with await PlayClient.connect(base_url, "apple", token) as client:
        episode = await client.start(seed=3)
        keys = [["ArrowRight"], ["ArrowDown"], ["ArrowLeft"], ["ArrowUp"]]
        turn = 0
        last_input = 0
        while not done.is_set():
            last_input = await client.send_input(keys[turn % 4])
            turn += 1
            await asyncio.sleep(0.1)
        await asyncio.sleep(0.3)
        await client.send({"type": "stop"})
        end = await client.next_message("end")
        texts = client.pending_messages()
        return {
            "episode": episode["episode"],
            "end": end,
            "frames": list(client.frames),
            "last_input": last_input,
            "errors": [message for message in texts if message["type"] == "error"],
        }


def test_fuzzed_sockets_get_named_errors_while_another_session_plays(
    tmp_path: Path, db_url: str
) -> None:
    server: LiveServer = start_server(tmp_path / "data", database_url=db_url)
    player_token = create_participant(server.base_url)
    flooder_token = create_participant(server.base_url)

    async def scenario() -> tuple[dict[str, Any], list[Counter[str]], dict[str, Any]]:
        done = asyncio.Event()
        player = asyncio.create_task(play_beside(server.base_url, player_token, done))
        await asyncio.sleep(0.5)
        try:
            fuzzers = await asyncio.gather(
                *(fuzz_connection(server.base_url, seed) for seed in range(FUZZ_CONNECTIONS))
            )
            fatal = await fatal_cases(server.base_url, flooder_token)
        finally:
            done.set()
        return await player, fuzzers, fatal

    try:
        played, fuzzers, fatal = asyncio.run(scenario())
        total: Counter[str] = sum(fuzzers, Counter())
        assert sum(total.values()) == FUZZ_CONNECTIONS * ROUNDS * MESSAGES_PER_CONNECTION
        assert {"not_json", "bad_message", "unknown_type", "unknown_key"} <= set(total)
        assert fatal["too_big"] == ("too_big", protocol.CLOSE_TOO_BIG)
        assert fatal["flood"] == ("rate_limited", protocol.CLOSE_POLICY)
        assert fatal["huge"] == ("", protocol.CLOSE_TOO_BIG)  # refused unread by the server
        assert fatal["too_many_errors"] == ("too_many_errors", protocol.CLOSE_POLICY)

        # The player beside the fuzzers: no error, frames in order, inputs applied, all steps kept.
        assert played["errors"] == []
        frames = played["frames"]
        assert [f.seq for f in frames] == sorted({f.seq for f in frames})
        assert frames[-1].input_id == played["last_input"]
        steps = played["end"]["steps"]
        assert steps > 0
        time.sleep(0.6)
        engine = server.engine()
        with engine.connect() as connection:
            indices = connection.execute(
                text('SELECT "index" FROM steps WHERE episode_id = :id ORDER BY "index"'),
                {"id": played["episode"]},
            ).scalars()
            assert list(indices) == list(range(steps))
        engine.dispose()
        assert httpx.get(f"{server.base_url}/healthz", timeout=5).status_code == 200
        assert server.process.poll() is None
        assert "Traceback" not in server.log(), server.log()[-3000:]
    finally:
        server.stop()
