"""Cost of the sliding-window limiter per throttled request: `take` in memory (one process's
count) beside the database limiter that every web process shares (SQLite, PostgreSQL).

    python -m bench.perf.limits [--calls 2000] [--threads 1 8] [--backends memory sqlite postgresql]

For each limiter and each thread count, `--calls` takes spread over 500 keys (client
addresses), with a limit none of them reaches (every take counts an event: the cost of an
allowed request; a refused one does the same work but the insert), on a freshly migrated
database (a SQLite file in a temporary folder, or a new PostgreSQL database on
`HUMANLIKE_TEST_POSTGRES_URL`, default `postgresql+psycopg://postgres@127.0.0.1:5432/test`,
dropped afterwards), through the web process's own engine (`app.db.make_engine`). Reported, one
row each: the take's wall time p50 / p99 (each thread's calls, all together), this process's CPU
per take, the database statements per take (BEGIN and COMMIT included, counted with
SQLAlchemy's events: each is a round trip to PostgreSQL), takes per second, and the machine's
load average before and after. Bounded: at most 20,000 calls and 32 threads.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, event

from app.db import make_engine, migrate
from app.web.limits import DatabaseWindowLimiter, MemoryWindowLimiter, SlidingWindowLimiter
from bench.databases import drop_scratch_database, scratch_database
from bench.stats import percentile

MAX_CALLS = 20_000
MAX_THREADS = 32
KEYS = 500


def count_round_trips(engine: Engine) -> list[int]:
    """A one-item list counting the engine's statements, BEGINs and COMMITs from now on."""
    counted = [0]

    def one(*_args: Any, **_kwargs: Any) -> None:
        counted[0] += 1

    event.listen(engine, "before_cursor_execute", one)
    event.listen(engine, "begin", one)
    event.listen(engine, "commit", one)
    return counted


def measure(limiter: SlidingWindowLimiter, calls: int, threads: int) -> dict[str, float]:
    """`calls` takes over `threads` threads; wall times per take, CPU and takes per second."""
    per_thread = max(1, calls // threads)
    latencies: list[float] = []
    guard = threading.Lock()
    barrier = threading.Barrier(threads + 1)

    def run(number: int) -> None:
        mine = []
        barrier.wait()
        for call in range(per_thread):
            key = f"10.0.{(number * per_thread + call) % KEYS // 256}.{call % 256}"
            started = time.perf_counter()
            wait = limiter.take(key)
            mine.append(time.perf_counter() - started)
            assert wait == 0, "the bench's limit is never reached"
        with guard:
            latencies.extend(mine)

    workers = [threading.Thread(target=run, args=(n,)) for n in range(threads)]
    for worker in workers:
        worker.start()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    barrier.wait()
    for worker in workers:
        worker.join()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    taken = per_thread * threads
    return {
        "calls": taken,
        "p50_us": percentile(latencies, 50) * 1e6,
        "p99_us": percentile(latencies, 99) * 1e6,
        "cpu_us": cpu / taken * 1e6,
        "per_s": taken / wall,
    }


def run_backend(backend: str, calls: int, threads: list[int]) -> list[dict[str, Any]]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-limits-") as directory:
        url = None if backend == "memory" else scratch_database(backend, Path(directory), "limits")
        engine = None
        try:
            if url is not None:
                migrate(url)
                engine = make_engine(url)
            for count in threads:
                # A limit no key reaches within the run: every take is an allowed request.
                limit = calls + 1
                limiter: SlidingWindowLimiter = (
                    MemoryWindowLimiter(limit, 60)
                    if engine is None
                    else DatabaseWindowLimiter(engine, f"bench{count}", limit, 60)
                )
                round_trips = count_round_trips(engine) if engine is not None else [0]
                load0 = os.getloadavg()[0]
                row = measure(limiter, calls, count)
                row.update(
                    backend=backend,
                    threads=count,
                    round_trips=round_trips[0] / row["calls"],
                    load=(load0, os.getloadavg()[0]),
                )
                rows.append(row)
                print(row, flush=True)
        finally:
            if engine is not None:
                engine.dispose()
            if url is not None:
                drop_scratch_database(url)
    return rows


def report(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| limiter | threads | takes | p50 | p99 | CPU per take | statements per take "
        "| takes/s | load before → after |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        name = "memory" if row["backend"] == "memory" else f"database ({row['backend']})"
        lines.append(
            f"| {name} | {row['threads']} | {row['calls']} | {row['p50_us']:.0f} µs "
            f"| {row['p99_us']:.0f} µs | {row['cpu_us']:.0f} µs | {row['round_trips']:.1f} "
            f"| {row['per_s']:.0f} | {row['load'][0]:.1f} → {row['load'][1]:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 8])
    parser.add_argument(
        "--backends",
        nargs="+",
        choices=["memory", "sqlite", "postgresql"],
        default=["memory", "sqlite", "postgresql"],
    )
    args = parser.parse_args(argv)
    calls = max(1, min(args.calls, MAX_CALLS))
    threads = [max(1, min(count, MAX_THREADS)) for count in args.threads]
    rows = [row for backend in args.backends for row in run_backend(backend, calls, threads)]
    print(report(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
