"""Streaming benchmark: N concurrent protocol clients each play Apple against one uvicorn process.

    python -m bench.perf.stream --clients 8 16 32 --seconds 30 --repeats 3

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
import random
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import psutil
from sqlalchemy import create_engine, text

from app.play.protocol import WS_MAX_SIZE
from bench.cli import check_range
from bench.stats import percentile
from bench.web_server import free_port, service_environment, start_when_healthy, stop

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
    """uvicorn over a migrated SQLite database in `data_dir`, per-message deflate off, as
    `humanlike run` starts it, with the participant and game caps past the bench's clients."""
    from app.db import migrate

    database_url = f"sqlite:///{data_dir / 'humanlike.db'}"
    migrate(database_url)
    port = free_port()
    caps = {"HUMANLIKE_PARTICIPANTS_PER_WINDOW": "100000", "HUMANLIKE_PLAY_MAX_GAMES": "1000"}
    env = service_environment(data_dir, database_url, caps)
    command = [
        sys.executable, "-m", "uvicorn", "app.web.main:create_app", "--factory",
        "--host", "127.0.0.1", "--port", str(port), "--ws-per-message-deflate", "false",
        "--ws-max-size", str(WS_MAX_SIZE),
        "--log-level", "warning",
    ]  # fmt: skip
    base_url = f"http://127.0.0.1:{port}"
    return start_when_healthy(command, env, data_dir / "server.log", base_url, 30), base_url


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


def client_process(
    base_url: str, tokens: list[str], seconds: float, first_seed: int
) -> tuple[list[ClientResult], int, float]:
    """`play_one` for each token, together; the results, how many clients failed (a starved
    server can miss a client's deadlines), and this process's CPU seconds."""

    async def play_all() -> list[ClientResult | BaseException]:
        return await asyncio.gather(
            *(play_one(base_url, t, seconds, first_seed + i) for i, t in enumerate(tokens)),
            return_exceptions=True,
        )

    started = time.process_time()
    outcomes = asyncio.run(play_all())
    results = [outcome for outcome in outcomes if isinstance(outcome, ClientResult)]
    return results, len(outcomes) - len(results), time.process_time() - started


def play_in_processes(
    base_url: str, tokens: list[str], seconds: float, processes: int, timeout_s: float
) -> tuple[list[ClientResult], int, float]:
    """The participants of `tokens` play at once, split over `processes` client processes
    (spawned, each waited for at most `timeout_s`); their results, how many failed, and the
    client processes' CPU seconds."""
    groups = [tokens[i::processes] for i in range(processes)]
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        pending = [
            pool.apply_async(client_process, (base_url, group, seconds, 1000 * i))
            for i, group in enumerate(groups)
            if group
        ]
        outcomes = [result.get(timeout=timeout_s) for result in pending]
    results = [result for outcome, _, _ in outcomes for result in outcome]
    return results, sum(failed for _, failed, _ in outcomes), sum(cpu for _, _, cpu in outcomes)


def latency_percentiles(results: list[ClientResult]) -> tuple[float, float]:
    """Key-to-frame latency p50 and p99 (ms) over every input of every client."""
    latencies = [ms for result in results for ms in result.latencies_ms]
    return percentile(latencies, 50), percentile(latencies, 99)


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
            results, failed, client_cpu_s = play_in_processes(
                base_url, tokens, seconds, client_processes, seconds + 60
            )
            if failed:
                raise RuntimeError(f"{failed} of {clients} clients failed")
            wall = time.monotonic() - wall_before
            cpu_after = server_process.cpu_times()
            server_cpu = (
                cpu_after.user + cpu_after.system - cpu_before.user - cpu_before.system
            ) / wall
            time.sleep(1.0)  # longer than the recorder's flush interval
            client_cpu = client_cpu_s / wall
            steps_lost = count_lost_steps(data_dir, results)
        finally:
            stop(server, 15)
    fps = [result.fps for result in results]
    latency_p50_ms, latency_p99_ms = latency_percentiles(results)
    return RunResult(
        clients=clients,
        fps_median=statistics.median(fps),
        fps_min=min(fps),
        latency_p50_ms=latency_p50_ms,
        latency_p99_ms=latency_p99_ms,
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
    check_range(parser, "clients", args.clients, 1, MAX_CLIENTS)
    check_range(parser, "seconds", [args.seconds], 1, MAX_SECONDS)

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
