"""Abuse probes against one real web process: what it holds, in memory and in its players' fps.

    python -m bench.perf.abuse [--churn-s 20] [--sockets 150] [--only churn,sockets,...]

Starts the web service as `humanlike run` starts it (`python -m app.web.server`, a migrated
SQLite database in a temporary directory, the default settings except
`HUMANLIKE_TRUSTED_PROXIES=127.0.0.1`, so that the bench can make participants from many
addresses with `X-Forwarded-For`), then runs each probe in turn and prints one line per probe:
the web process's resident memory before, at its peak during and after the probe, and what the
server answered. Three neighbour players (their own participants) play Apple through the
probes that concern play, and their steps per second (from the frames' step counter) and
key-to-frame latency (p50) are reported beside a baseline measured alone first.

Probes (all bounded: seconds, not minutes):

- `churn`: one token opens a socket, sends `start` and closes, as fast as 4 loops can, for
  `--churn-s` seconds.
- `sockets`: one token opens `--sockets` sockets and sends `start` on each (held open 8 s);
  then `--sockets` distinct participants do the same (the global cap).
- `participants`: 2,000 `POST /api/participants` from one address.
- `logins`: 16 concurrent failed logins with distinct e-mails (real argon2, 64 MiB each), then
  100 more in a row from one address.
- `slow`: 500 connections that send half a request head; how many are still open after the
  header timeout (10 s) and 2 s more.
- `bodies`: a 50 MB JSON body with its Content-Length, and 200 MB chunked without one.

The attackers run in a child process, so that their own CPU does not count against the
neighbours in this one. Loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import multiprocessing
import socket
import statistics
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import psutil

from app.db import migrate
from app.play.client import PlayClient
from bench.web_server import start_web_server, stop

MB = 1024 * 1024


def start_server(
    data_dir: Path, extra_env: dict[str, str] | None = None
) -> tuple[subprocess.Popen[bytes], str]:
    """The web service on a fresh SQLite database, trusting the bench's loopback proxy so that
    it can make participants from many addresses."""
    url = f"sqlite:///{data_dir / 'humanlike.db'}"
    migrate(url)
    return start_web_server(
        data_dir, url, {"HUMANLIKE_TRUSTED_PROXIES": "127.0.0.1", **(extra_env or {})}
    )


class Memory:
    """Samples a process's RSS every 20 ms while in a `with` block: before, peak, after."""

    def __init__(self, pid: int) -> None:
        self.process = psutil.Process(pid)
        self.before = self.peak = self.after = 0

    def rss(self) -> int:
        return int(self.process.memory_info().rss)

    @contextlib.contextmanager
    def watch(self) -> Iterator[Memory]:
        self.before = self.peak = self.rss()
        stop = threading.Event()

        def sample() -> None:
            while not stop.wait(0.02):
                self.peak = max(self.peak, self.rss())

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            yield self
        finally:
            stop.set()
            sampler.join()
            time.sleep(0.5)
            self.after = self.rss()
            self.peak = max(self.peak, self.after)

    def line(self) -> str:
        return f"RSS {self.before / MB:.0f} → peak {self.peak / MB:.0f} → {self.after / MB:.0f} MB"


_address = 0


def participant(base_url: str) -> str:
    """A new participant from a new (forwarded) address."""
    global _address
    _address += 1
    forwarded = f"10.{_address // 65536 % 256}.{_address // 256 % 256}.{_address % 256}"
    response = httpx.post(
        f"{base_url}/api/participants",
        json={"consent": True},
        headers={"X-Forwarded-For": forwarded},
    )
    response.raise_for_status()
    return str(response.json()["token"])


# -- neighbours ------------------------------------------------------------------------------


async def neighbour(base_url: str, token: str, seconds: float) -> tuple[float, float]:
    """Plays Apple for `seconds`, changing keys every 0.3 s: (steps/s, latency p50 ms)."""
    client = await PlayClient.connect(base_url, "apple", token)
    try:
        await client.send({"type": "start", "seed": None})
        answer = await client.next_message(("episode", "error"), timeout=20)
        if answer["type"] != "episode":
            raise RuntimeError(f"a neighbour could not start: {answer}")
        keys = [["ArrowUp"], ["ArrowLeft"], ["ArrowDown"], ["ArrowRight"]]
        started = time.monotonic()
        number = 0
        while time.monotonic() - started < seconds:
            await client.send_input(keys[number % 4])
            number += 1
            await asyncio.sleep(0.3)
        frames = [f for f in client.frames if f.received_at >= started + 0.5]
        steps = (
            (frames[-1].step - frames[0].step) / (frames[-1].received_at - frames[0].received_at)
            if len(frames) > 1
            else 0.0
        )
        latencies = []
        for input_id, sent_at in client.input_sent_at.items():
            seen = next((f for f in client.frames if f.input_id >= input_id), None)
            if seen is not None:
                latencies.append((seen.received_at - sent_at) * 1000)
        with contextlib.suppress(Exception):
            await client.send({"type": "stop"})
        return steps, statistics.median(latencies) if latencies else float("nan")
    finally:
        await client.close()


def neighbours(base_url: str, tokens: list[str], seconds: float) -> str:
    async def play() -> list[tuple[float, float]]:
        return await asyncio.gather(*(neighbour(base_url, t, seconds) for t in tokens))

    results = asyncio.run(play())
    steps = statistics.median(r[0] for r in results)
    latency = statistics.median(r[1] for r in results)
    return f"neighbours {steps:.1f} steps/s, latency p50 {latency:.0f} ms"


# -- attackers (in a child process) ----------------------------------------------------------


def _attack(name: str, args: tuple[Any, ...], results: Any) -> None:
    results.put(asyncio.run(ATTACKS[name](*args)))


def in_child(name: str, *args: Any) -> tuple[multiprocessing.Process, Any]:
    results: Any = multiprocessing.get_context("fork").Queue()
    child = multiprocessing.get_context("fork").Process(target=_attack, args=(name, args, results))
    child.start()
    return child, results


async def churn(base_url: str, token: str, seconds: float) -> dict[str, int]:
    counts = {"episode": 0, "error": 0, "failed": 0}
    deadline = time.monotonic() + seconds

    async def loop() -> None:
        while time.monotonic() < deadline:
            try:
                client = await PlayClient.connect(base_url, "apple", token)
                await client.send({"type": "start", "seed": None})
                answer = await client.next_message(("episode", "error"), timeout=5)
                counts["episode" if answer["type"] == "episode" else "error"] += 1
                await client.close()
            except Exception:
                counts["failed"] += 1

    await asyncio.gather(*(loop() for _ in range(4)))
    return counts


async def hold(base_url: str, tokens: list[str], seconds: float) -> dict[str, int]:
    counts: dict[str, int] = {}
    clients = []

    async def one(token: str) -> None:
        try:
            client = await PlayClient.connect(base_url, "apple", token)
            clients.append(client)
            await client.send({"type": "start", "seed": None})
            answer = await client.next_message(("episode", "error"), timeout=10)
            key = "episode" if answer["type"] == "episode" else answer.get("code", "error")
        except Exception:
            key = "failed"
        counts[key] = counts.get(key, 0) + 1

    await asyncio.gather(*(one(token) for token in tokens))
    await asyncio.sleep(seconds)
    await asyncio.gather(*(client.close() for client in clients))
    return counts


ATTACKS: dict[str, Callable[..., Any]] = {"churn": churn, "hold": hold}


# -- the probes ------------------------------------------------------------------------------


def probe_churn(base_url: str, memory: Memory, tokens: list[str], args: Any) -> str:
    token = participant(base_url)
    with memory.watch():
        play, counts = _during_attack(base_url, tokens, "churn", token, args.churn_s)
    rate = counts["episode"] / args.churn_s
    return f"churn {args.churn_s:.0f} s: {counts} ({rate:.0f} starts/s); {play}; {memory.line()}"


def _during_attack(
    base_url: str, tokens: list[str], attack: str, *attack_args: Any
) -> tuple[str, Any]:
    """The neighbours start playing, then the attack runs in a child process."""
    play: list[str] = []
    playing = threading.Thread(target=lambda: play.append(neighbours(base_url, tokens, 9)))
    playing.start()
    time.sleep(1.0)
    child, results = in_child(attack, base_url, *attack_args)
    child.join(60)
    playing.join(60)
    return play[0] if play else "neighbours failed", results.get(timeout=5)


def probe_sockets(base_url: str, memory: Memory, tokens: list[str], args: Any) -> list[str]:
    lines = []
    token = participant(base_url)
    with memory.watch():
        play, counts = _during_attack(base_url, tokens, "hold", [token] * args.sockets, 6.0)
    lines.append(f"{args.sockets} sockets, one token: {counts}; {play}; {memory.line()}")
    many = [participant(base_url) for _ in range(args.sockets)]
    with memory.watch():
        play, counts = _during_attack(base_url, tokens, "hold", many, 6.0)
    lines.append(f"{args.sockets} sockets, as many tokens: {counts}; {play}; {memory.line()}")
    return lines


def probe_participants(base_url: str, memory: Memory, *_: Any) -> str:
    codes: dict[int, int] = {}
    with memory.watch(), httpx.Client(base_url=base_url) as client:
        started = time.monotonic()
        for _ in range(2000):
            code = client.post("/api/participants", json={"consent": True}).status_code
            codes[code] = codes.get(code, 0) + 1
        elapsed = time.monotonic() - started
    return f"2,000 new participants, one address, {elapsed:.1f} s: {codes}; {memory.line()}"


def probe_logins(base_url: str, memory: Memory, *_: Any) -> list[str]:
    async def flood(count: int, concurrent: bool) -> dict[int, int]:
        async with httpx.AsyncClient(base_url=base_url, timeout=30) as client:
            page = await client.get("/login")
            token = page.text.split('name="csrf_token" value="')[1].split('"')[0]

            async def attempt(number: int) -> int:
                form = {"email": f"u{number}@x.org", "password": "wrong-pw", "csrf_token": token}
                return (await client.post("/login", data=form)).status_code

            if concurrent:
                codes = await asyncio.gather(*(attempt(n) for n in range(count)))
            else:
                codes = [await attempt(n) for n in range(count)]
        counted: dict[int, int] = {}
        for code in codes:
            counted[code] = counted.get(code, 0) + 1
        return counted

    with memory.watch():
        burst = asyncio.run(flood(16, True))
    first = f"16 concurrent logins, distinct e-mails: {burst}; {memory.line()}"
    with memory.watch():
        row = asyncio.run(flood(100, False))
    return [first, f"100 failed logins in a row, one address: {row}; {memory.line()}"]


def probe_slow(base_url: str, memory: Memory, *_: Any) -> str:
    port = int(base_url.rsplit(":", 1)[1])
    with memory.watch():
        sockets = []
        for _ in range(500):
            sock = socket.create_connection(("127.0.0.1", port))
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
            sockets.append(sock)
        opened_at = time.monotonic()
        healthz_ms = (time.monotonic(), httpx.get(f"{base_url}/healthz").status_code)
        answered_ms = (time.monotonic() - healthz_ms[0]) * 1000
        time.sleep(max(0.0, 12.0 - (time.monotonic() - opened_at)))
        still_open = 0
        for sock in sockets:
            sock.settimeout(0.01)
            try:
                still_open += sock.recv(1) != b""
            except TimeoutError:
                still_open += 1
            except OSError:
                pass
            sock.close()
    return (
        f"500 half-sent requests: {still_open} still open after 12 s (healthz meanwhile "
        f"{healthz_ms[1]} in {answered_ms:.0f} ms); {memory.line()}"
    )


def probe_bodies(base_url: str, memory: Memory, *_: Any) -> list[str]:
    body = b'{"consent": true' + b" " * (50 * 1000 * 1000) + b"}"
    with memory.watch():
        code = httpx.post(
            f"{base_url}/api/participants",
            content=body,
            headers={"content-type": "application/json"},
            timeout=60,
        ).status_code
    first = f"50 MB JSON body with Content-Length: {code}; {memory.line()}"
    sent = 0

    def chunks() -> Iterator[bytes]:
        nonlocal sent
        yield b'{"consent": true'
        for _ in range(200):
            sent += MB
            yield b" " * MB
        yield b"}"

    with memory.watch():
        try:
            answer = httpx.post(
                f"{base_url}/api/participants",
                content=chunks(),
                headers={"content-type": "application/json"},
                timeout=60,
            ).status_code
        except httpx.HTTPError as error:
            answer = f"connection closed ({type(error).__name__})"  # type: ignore[assignment]
    second = f"200 MB chunked body: {answer} after {sent / MB:.0f} MB sent; {memory.line()}"
    return [first, second]


PROBES: dict[str, Callable[..., Any]] = {
    "churn": probe_churn,
    "sockets": probe_sockets,
    "participants": probe_participants,
    "logins": probe_logins,
    "slow": probe_slow,
    "bodies": probe_bodies,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--churn-s", type=float, default=20.0)
    parser.add_argument("--sockets", type=int, default=150)
    parser.add_argument("--only", default=",".join(PROBES), help="comma-separated probes")
    parser.add_argument(
        "--set", action="append", default=[], metavar="HUMANLIKE_X=V", help="a server setting"
    )
    args = parser.parse_args()
    args.churn_s = min(args.churn_s, 60.0)
    args.sockets = min(args.sockets, 300)
    with tempfile.TemporaryDirectory(prefix="humanlike-abuse-") as tmp:
        extra = dict(item.split("=", 1) for item in args.set)
        process, base_url = start_server(Path(tmp), extra)
        try:
            memory = Memory(process.pid)
            tokens = [participant(base_url) for _ in range(3)]
            print(f"baseline: {neighbours(base_url, tokens, 6)}; RSS {memory.rss() / MB:.0f} MB")
            for name in args.only.split(","):
                result = PROBES[name](base_url, memory, tokens, args)
                for line in result if isinstance(result, list) else [result]:
                    print(line, flush=True)
        finally:
            stop(process, 20)


if __name__ == "__main__":
    main()
