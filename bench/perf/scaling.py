"""Several web processes: 1 process against 2 behind nginx, side by side in one run.

    python -m bench.perf.scaling --players 32 48 64 96 --processes 1 2 --seconds 30

For each process count it starts `humanlike serve --web-processes N` once (N = 1: the uvicorn
process alone, no proxy; N > 1: N web processes behind nginx), each on a fresh PostgreSQL
database (`--postgres-url`, default the test server's); then, for each player count, runs it on
every tier in turn (interleaved, so the machine's changing load falls on all alike), connecting
play-protocol clients (`bench.perf.stream.play_one`, over `--client-processes` processes), each
playing one Apple episode for `--seconds` and changing its held keys every 150-450 ms, every
client a new participant (so the proxy spreads them by its participant hash). Per run:

- fps per client (frames received / seconds played): median and minimum over clients;
- key-to-frame latency p50 and p99 over all inputs (`bench.perf.stream`'s definition);
- CPU per delivered frame: CPU seconds of the web processes and of nginx over the run, divided
  by the frames all clients received (ms), and nginx's own share (the proxy's cost per frame);
- players per web process (the hash's spread), and the machine's load average;
- steps lost: steps each `end` reported minus the rows stored, plus 1 for a gap (must be 0);
- clients failed: clients that missed a deadline of the protocol client (a starved server).

Prints one Markdown table row per run, the run's raw numbers as an HTML comment on stderr.
Loopback only; at most 128 players and 60 s per episode.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import psutil
from sqlalchemy import create_engine, text

from bench.cli import check_range
from bench.databases import POSTGRES_ADMIN, create_postgres_database, drop_postgres_database
from bench.paths import PROJECT_ROOT
from bench.perf.stream import ClientResult, latency_percentiles, play_in_processes
from bench.web_server import answers_healthz, free_port, service_environment, stop

MAX_PLAYERS = 128
MAX_SECONDS = 60.0
WEB_LINE = re.compile(r"^web process (\d+): pid (\d+) on 127\.0\.0\.1:(\d+)$", re.MULTILINE)
PROXY_LINE = re.compile(r"^proxy: nginx pid (\d+)", re.MULTILINE)


@dataclass
class Tier:
    processes: int
    base_url: str
    supervisor: subprocess.Popen[bytes]
    log: Path
    web_pids: list[int]
    proxy_pids: list[int]
    """nginx's master and its worker (the worker does the proxying)."""
    database_url: str


@dataclass
class RunResult:
    processes: int
    players: int
    fps_median: float
    fps_min: float
    latency_p50_ms: float
    latency_p99_ms: float
    cpu_ms_per_frame: float
    proxy_ms_per_frame: float
    web_cpu_cores: float
    client_cpu_cores: float
    """The load generator's own CPU: on this machine it shares the two cores with the tier."""
    players_per_process: list[int]
    load_average: float
    steps_lost: int
    clients_failed: int


def start_tier(processes: int, database_url: str, data_dir: Path) -> Tier:
    port = free_port()
    env = service_environment(
        data_dir,
        database_url,
        {
            "HUMANLIKE_PORT": str(port),
            "HUMANLIKE_ADMIN_PASSWORD": "bench-only-admin",
            "HUMANLIKE_PLAY_MAX_GAMES": str(MAX_PLAYERS),
            "HUMANLIKE_PARTICIPANTS_PER_WINDOW": "100000",
        },
    )
    output = data_dir / "serve.log"
    command = [sys.executable, "-m", "app.cli", "serve", "--web-processes", str(processes)]
    with output.open("wb") as log:
        supervisor = subprocess.Popen(command, cwd=PROJECT_ROOT, env=env, stdout=log, stderr=log)
    base_url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if supervisor.poll() is not None:
            raise RuntimeError(f"serve exited: {output.read_text(errors='replace')[-2000:]}")
        printed = output.read_text(errors="replace")
        ports = [int(p) for _, _, p in WEB_LINE.findall(printed)] or [port]
        urls = [*(f"http://127.0.0.1:{p}" for p in ports), base_url]
        if all(answers_healthz(url, 0) for url in urls):
            if processes == 1:
                return Tier(1, base_url, supervisor, output, [supervisor.pid], [], database_url)
            proxy = PROXY_LINE.search(printed)
            assert proxy is not None
            master = psutil.Process(int(proxy.group(1)))
            proxy_pids = [master.pid, *(child.pid for child in master.children())]
            pids = [int(pid) for _, pid, _ in WEB_LINE.findall(printed)]
            return Tier(processes, base_url, supervisor, output, pids, proxy_pids, database_url)
        time.sleep(0.5)
    supervisor.kill()
    raise RuntimeError("the service did not start within 180 s")


def stop_tier(tier: Tier) -> None:
    """Stop the tier, and show on stderr what its processes and nginx logged as warnings or
    errors (an uneven spread of players, say, is explained there: nginx marks a web process
    down for `fail_timeout` after a failed connection and hashes its players elsewhere)."""
    stop(tier.supervisor, 30)
    logged = tier.log.read_text(errors="replace").splitlines()
    notable = [line for line in logged if re.search(r"\[(warn|error|crit)\]|ERROR|WARNING", line)]
    print(
        f"<!-- {tier.processes} web processes logged {len(notable)} warnings or errors -->",
        file=sys.stderr,
    )
    for line in notable[:40]:
        print(f"<!--   {line[:300]} -->", file=sys.stderr)


def cpu_seconds(pids: list[int]) -> list[float]:
    times = [psutil.Process(pid).cpu_times() for pid in pids]
    return [t.user + t.system for t in times]


def run_once(tier: Tier, players: int, seconds: float, client_processes: int) -> RunResult:
    from app.play.client import create_participant

    tokens = [create_participant(tier.base_url) for _ in range(players)]
    proxy = tier.proxy_pids
    web_before, proxy_before = cpu_seconds(tier.web_pids), cpu_seconds(proxy)
    wall_before = time.monotonic()
    results, failed, client_cpu_s = play_in_processes(
        tier.base_url, tokens, seconds, client_processes, seconds + 120
    )
    wall = time.monotonic() - wall_before
    web_cpu = sum(cpu_seconds(tier.web_pids)) - sum(web_before)
    proxy_cpu = sum(cpu_seconds(proxy)) - sum(proxy_before)
    load_average = os.getloadavg()[0]
    time.sleep(1.5)  # longer than the recorders' flush interval
    frames = sum(result.fps * seconds for result in results)
    fps = [result.fps for result in results]
    latency_p50_ms, latency_p99_ms = latency_percentiles(results)
    lost, per_process = stored_outcome(tier.database_url, results)
    return RunResult(
        processes=tier.processes,
        players=players,
        fps_median=statistics.median(fps),
        fps_min=min(fps),
        latency_p50_ms=latency_p50_ms,
        latency_p99_ms=latency_p99_ms,
        cpu_ms_per_frame=1000 * (web_cpu + proxy_cpu) / frames,
        proxy_ms_per_frame=1000 * proxy_cpu / frames,
        web_cpu_cores=web_cpu / wall,
        client_cpu_cores=client_cpu_s / wall,
        players_per_process=per_process,
        load_average=load_average,
        steps_lost=lost,
        clients_failed=failed,
    )


def stored_outcome(database_url: str, results: list[ClientResult]) -> tuple[int, list[int]]:
    """Steps lost over all episodes, and how many episodes each server process ran."""
    engine = create_engine(database_url)
    lost = 0
    owners: dict[str, int] = {}
    try:
        with engine.connect() as connection:
            for result in results:
                count, last, owner = connection.execute(
                    text(
                        'SELECT COUNT(s."index"), MAX(s."index"), e.server_instance '
                        "FROM episodes e LEFT JOIN steps s ON s.episode_id = e.id WHERE e.id = :id "
                        "GROUP BY e.server_instance"
                    ),
                    {"id": result.episode_id},
                ).one()
                contiguous = count == 0 or last == count - 1
                lost += result.steps_reported - count + (0 if contiguous else 1)
                owners[owner] = owners.get(owner, 0) + 1
    finally:
        engine.dispose()
    return lost, sorted(owners.values(), reverse=True)


def replay_ms(game: str, repeats: int = 3) -> tuple[int, float]:
    """Steps of a full-length episode of `game` (random actions, seeded) and the median time
    `PlaySession.replay` takes to rebuild it (the CPU a resume on another process costs)."""
    from app.play.actors import HumanActor
    from app.play.episode import DiscardSink, EpisodeHistory
    from app.play.session import PlaySession, _jsonable
    from games import GAMES

    spec = GAMES[game]
    env = spec.make_play_env()
    env.action_space.seed(7)
    observation, _ = env.reset(seed=7)
    actions, rewards, last_observation = [], [], observation
    for _ in range(round(spec.fps * spec.duration_s)):
        action = env.action_space.sample()
        last_observation = observation
        observation, reward, terminated, truncated, _ = env.step(action)
        actions.append(_jsonable(action))
        rewards.append(float(reward))
        if terminated or truncated:
            break
    env.close()
    history = EpisodeHistory(
        episode_id="bench",
        game=game,
        seed=7,
        participant_id=None,
        actions=actions,
        rewards=rewards,
        last_observation=last_observation,
        last_input_id=0,
        first_seq=1,
        previous_instance=None,
        previous_status="running",
    )
    timings = []
    for _ in range(repeats):
        session = PlaySession(spec, HumanActor(spec), DiscardSink(), seed=7)
        started = time.perf_counter()
        session.replay(history)
        timings.append(1000 * (time.perf_counter() - started))
        session.env.close()
    return len(actions), statistics.median(timings)


def row(run: RunResult) -> str:
    proxy = f"{run.proxy_ms_per_frame:.3f}" if run.processes > 1 else "–"
    return (
        f"| {run.processes} | {run.players} | {run.fps_median:.1f} | {run.fps_min:.1f} "
        f"| {run.latency_p50_ms:.1f} | {run.latency_p99_ms:.1f} "
        f"| {run.cpu_ms_per_frame:.2f} | {proxy} | {run.web_cpu_cores:.2f} "
        f"| {run.client_cpu_cores:.2f} "
        f"| {'/'.join(str(n) for n in run.players_per_process)} "
        f"| {run.load_average:.1f} | {run.steps_lost} | {run.clients_failed} |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--players", type=int, nargs="+", default=[32, 48, 64, 96])
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--client-processes", type=int, default=2)
    parser.add_argument("--postgres-url", default=POSTGRES_ADMIN)
    parser.add_argument(
        "--replay",
        nargs="+",
        metavar="GAME",
        help="instead: the time to rebuild a full episode of each GAME by replay",
    )
    args = parser.parse_args(argv)
    if args.replay:
        print("| game | steps replayed | replay ms (median of 3) |")
        print("|---|---|---|")
        for game in args.replay:
            steps, ms = replay_ms(game)
            print(f"| {game} | {steps} | {ms:.0f} |", flush=True)
        return 0
    check_range(parser, "players", args.players, 1, MAX_PLAYERS)
    check_range(parser, "seconds", [args.seconds], 1, MAX_SECONDS)

    print(
        "| web processes | players | fps median | fps min | key-to-frame p50 ms | p99 ms "
        "| CPU ms / frame (all) | proxy CPU ms / frame | web CPU (cores) | clients' CPU (cores) "
        "| players per process "
        "| load average | steps lost | clients failed |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    tiers: list[Tier] = []
    databases: list[str] = []
    with tempfile.TemporaryDirectory(prefix="bench-scaling-") as tmp:
        try:
            for processes in args.processes:
                databases.append(create_postgres_database(args.postgres_url, "bench_scaling_"))
                data_dir = Path(tmp) / f"processes-{processes}"
                data_dir.mkdir()
                tiers.append(start_tier(processes, databases[-1], data_dir))
            # Interleaved: each player count on every tier in turn, so that the machine's
            # changing load falls on both alike.
            for players in args.players:
                for tier in tiers:
                    run = run_once(tier, players, args.seconds, args.client_processes)
                    print(f"<!-- one run: {run} -->", file=sys.stderr, flush=True)
                    print(row(run), flush=True)
        finally:
            for tier in tiers:
                stop_tier(tier)
            for database_url in databases:
                drop_postgres_database(args.postgres_url, database_url)
    return 0


if __name__ == "__main__":
    sys.exit(main())
