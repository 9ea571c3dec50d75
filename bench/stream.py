"""Streaming benchmark: N concurrent protocol clients each play Apple against one uvicorn process.

    python -m bench.stream --clients 8 16 32 --seconds 30 --repeats 3

For each N it starts a fresh uvicorn process on the loopback interface (a migrated SQLite
database in a temporary directory, per-message deflate off, as `humanlike run` starts it),
connects N clients of the play protocol (`app.play.client.PlayClient`, split over
`--client-processes` processes), and lets each play one Apple episode for `--seconds` while it
changes its held keys every 150-450 ms. It reports per N (medians over the repeats):

- delivered fps per client: frames received / seconds played, median and minimum over clients;
- key-to-frame latency p50 and p99 over all inputs: from an input's send to the arrival of the
  first frame whose header shows that input applied (`input_id` >= its id);
- server CPU: CPU seconds of the uvicorn process / wall seconds (1.0 = one core busy);
- steps lost: steps the server reported at `end` minus the rows in the database (must be 0).

Bounded: at most 64 clients, 60 s per episode, and every run is stopped after a deadline; the
server is stopped at the end of each run. Loopback only. A client runs an episode to its end
when `--seconds` is the game's full 30 s; shorter runs send `stop`.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import psutil
from sqlalchemy import create_engine, text

from app.play.protocol import WS_MAX_SIZE
from bench.web_server import answers_healthz, free_port

MAX_CLIENTS = 64
MAX_SECONDS = 60.0
KEY_SETS = [
    [],
    ["ArrowRight"],
    ["ArrowLeft"],
    ["ArrowUp"],
    ["ArrowDown"],
    ["ArrowRight", "ArrowDown"],
    ["ArrowLeft", "ArrowUp"],
]
PROJECT_ROOT = Path(__file__).resolve().parent.parent


@dataclass
class ClientResult:
    episode_id: str
    fps: float
    latencies_ms: list[float]
    steps_reported: int


@dataclass
class RunResult:
    clients: int
    fps_median: float
    fps_min: float
    latency_p50_ms: float
    latency_p99_ms: float
    server_cpu: float
    client_cpu: float
    steps_lost: int


def start_server(data_dir: Path) -> tuple[subprocess.Popen[bytes], str]:
    from app.db import migrate

    database_url = f"sqlite:///{data_dir / 'humanlike.db'}"
    migrate(database_url)
    port = free_port()
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("HUMANLIKE_")},
        "HUMANLIKE_DATA_DIR": str(data_dir),
        "HUMANLIKE_DATABASE_URL": database_url,
        "HUMANLIKE_SECRET_KEY": "bench-only",
        "HUMANLIKE_PARTICIPANTS_PER_WINDOW": "100000",
        "HUMANLIKE_PLAY_MAX_GAMES": "1000",
        "SDL_VIDEODRIVER": "dummy",
        "SDL_AUDIODRIVER": "dummy",
    }
    command = [
        sys.executable, "-m", "uvicorn", "app.web.main:create_app", "--factory",
        "--host", "127.0.0.1", "--port", str(port), "--ws-per-message-deflate", "false",
        "--ws-max-size", str(WS_MAX_SIZE),
        "--log-level", "warning",
    ]  # fmt: skip
    log = (data_dir / "server.log").open("wb")
    process = subprocess.Popen(command, cwd=PROJECT_ROOT, env=env, stdout=log, stderr=log)
    base_url = f"http://127.0.0.1:{port}"
    if answers_healthz(base_url, 30):
        return process, base_url
    process.kill()
    raise RuntimeError("the server did not start within 30 s")


async def play_one(base_url: str, token: str, seconds: float, seed: int) -> ClientResult:
    from app.play.client import PlayClient

    rng = random.Random(seed)
    async with await PlayClient.connect(base_url, "apple", token) as client:
        episode = await client.start(seed=seed)
        started = time.monotonic()
        deadline = started + seconds
        ended: dict[str, Any] | None = None
        while time.monotonic() < deadline:
            await client.send_input(rng.choice(KEY_SETS))
            try:
                ended = await client.next_message("end", timeout=rng.uniform(0.15, 0.45))
                break
            except TimeoutError:
                continue
        played = time.monotonic() - started
        if ended is None:
            await client.send({"type": "stop"})
            ended = await client.next_message("end", timeout=10)
        frames = [f for f in client.frames if f.received_at <= started + played]
        latencies = []
        frame_index = 0
        for input_id, sent_at in sorted(client.input_sent_at.items()):
            while frame_index < len(frames) and frames[frame_index].input_id < input_id:
                frame_index += 1
            if frame_index < len(frames):
                latencies.append((frames[frame_index].received_at - sent_at) * 1000)
        return ClientResult(episode["episode"], len(frames) / played, latencies, ended["steps"])


def client_process(base_url: str, tokens: list[str], seconds: float, first_seed: int) -> Any:
    async def play_all() -> list[ClientResult]:
        return await asyncio.gather(
            *(play_one(base_url, t, seconds, first_seed + i) for i, t in enumerate(tokens))
        )

    started = time.process_time()
    results = asyncio.run(play_all())
    return results, time.process_time() - started


def run_once(clients: int, seconds: float, client_processes: int) -> RunResult:
    from app.play.client import create_participant

    with tempfile.TemporaryDirectory(prefix="bench-stream-") as tmp:
        data_dir = Path(tmp)
        server, base_url = start_server(data_dir)
        try:
            tokens = [create_participant(base_url) for _ in range(clients)]
            server_process = psutil.Process(server.pid)
            cpu_before = server_process.cpu_times()
            wall_before = time.monotonic()
            groups = [tokens[i::client_processes] for i in range(client_processes)]
            context = multiprocessing.get_context("spawn")
            with context.Pool(client_processes) as pool:
                pending = [
                    pool.apply_async(client_process, (base_url, group, seconds, 1000 * i))
                    for i, group in enumerate(groups)
                    if group
                ]
                outcomes = [result.get(timeout=seconds + 60) for result in pending]
            wall = time.monotonic() - wall_before
            cpu_after = server_process.cpu_times()
            server_cpu = (
                cpu_after.user + cpu_after.system - cpu_before.user - cpu_before.system
            ) / wall
            time.sleep(1.0)  # longer than the recorder's flush interval
            results = [result for outcome, _ in outcomes for result in outcome]
            client_cpu = sum(cpu for _, cpu in outcomes) / wall
            steps_lost = count_lost_steps(data_dir, results)
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(timeout=15)
            except subprocess.TimeoutExpired:
                server.kill()
    fps = [result.fps for result in results]
    latencies = np.array([ms for result in results for ms in result.latencies_ms])
    return RunResult(
        clients=clients,
        fps_median=statistics.median(fps),
        fps_min=min(fps),
        latency_p50_ms=float(np.percentile(latencies, 50)),
        latency_p99_ms=float(np.percentile(latencies, 99)),
        server_cpu=server_cpu,
        client_cpu=client_cpu,
        steps_lost=steps_lost,
    )


def count_lost_steps(data_dir: Path, results: list[ClientResult]) -> int:
    engine = create_engine(f"sqlite:///{data_dir / 'humanlike.db'}")
    lost = 0
    try:
        with engine.connect() as connection:
            for result in results:
                stored = connection.execute(
                    text('SELECT COUNT(*), MAX("index") FROM steps WHERE episode_id = :id'),
                    {"id": result.episode_id},
                ).one()
                count, last = stored[0], stored[1]
                contiguous = count == 0 or last == count - 1
                lost += result.steps_reported - count + (0 if contiguous else 1)
    finally:
        engine.dispose()
    return lost


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, nargs="+", default=[8, 16, 32])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--client-processes", type=int, default=1)
    args = parser.parse_args(argv)
    if max(args.clients) > MAX_CLIENTS or min(args.clients) < 1:
        parser.error(f"--clients must be between 1 and {MAX_CLIENTS}")
    if not 1 <= args.seconds <= MAX_SECONDS:
        parser.error(f"--seconds must be between 1 and {MAX_SECONDS}")

    print(
        "| clients | fps median | fps min | key-to-frame p50 ms | p99 ms | server CPU (cores) "
        "| client CPU (cores) | steps lost |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for clients in args.clients:
        runs = [run_once(clients, args.seconds, args.client_processes) for _ in range(args.repeats)]
        for run in runs:
            print(f"<!-- {clients} clients, one run: {run} -->", file=sys.stderr, flush=True)

        def median(field: str, runs: list[RunResult] = runs) -> float:
            return statistics.median(getattr(run, field) for run in runs)

        print(
            f"| {clients} | {median('fps_median'):.1f} | {median('fps_min'):.1f} "
            f"| {median('latency_p50_ms'):.1f} | {median('latency_p99_ms'):.1f} "
            f"| {median('server_cpu'):.2f} | {median('client_cpu'):.2f} "
            f"| {sum(run.steps_lost for run in runs)} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
