"""Study benchmark: many participants answering and loading clips against one web process.

    python -m bench.perf.study [--participants 200] [--backends sqlite postgresql]
                          [--client-processes 2] [--runs 2] [--proxy] [--lean-clients]
                          [--write]

For each backend it starts the web service as `humanlike run` starts it (`python -m
app.web.server`, a freshly migrated database: a SQLite file in a temporary directory, or a new
PostgreSQL database on `HUMANLIKE_TEST_POSTGRES_URL`, default
`postgresql+psycopg://postgres@127.0.0.1:5432/test`, dropped afterwards), creates and opens a
study of three sources with two clips each (clip rows over files of `--clip-kib` random bytes,
the size of a 15 s Apple clip; the server only streams them), then runs two phases, each
participant with its own HTTP client (its cookie). The participants are spread over
`--client-processes` processes, each with its own asyncio loop, so that the clients' work is
not a queue in front of the server's; the processes start each phase together (a barrier).

- answers: `--participants` join at once, then each answers its six items, waiting a uniform
  1–3 s before each answer. Reported: the answer's latency (send to 201) p50 / p99 / max, the
  answers sent, refused or failed, and lost (sent and acknowledged but not in the database).
- clips: the same participants fetch their clips whole, one after another, for `--clip-s`
  seconds; reported: clip bytes served per second and requests per second, the clip
  request's latency p50 / p99, and the requests that failed. With `--lean-clients` each
  participant fetches them on one kept-alive connection of its own written for this
  (`LeanConnection`: a GET with the participant's cookies, a `Content-Length` body read back),
  at a small share of httpx's CPU a request, so that on a small machine the clients' work
  is less of what the clip's latency measures (a browser's HTTP stack is not Python's).

Also, per phase, the server's CPU and the client processes' CPU (CPU seconds / wall seconds),
the server's CPU per answer (its CPU seconds through the answers phase / answers sent),
the machine's load average, and every failed or refused request by its kind (the exception or
the HTTP status). `--runs` repeats the whole for each backend, one row per run; `--logs DIR`
keeps each run's server log; `--profile DIR` samples the server with py-spy through each answers
phase (every thread, waits included: py-spy's raw collapsed stacks, one file per run).
`--proxy` puts the web process behind nginx as `humanlike run --web-processes N` configures it
(PostgreSQL only): the web process checks each clip's fetcher and nginx sends the bytes
(`X-Accel-Redirect`); the server's CPU is then the web process's and nginx's together.
Bounded: at most 500 participants, 8 client processes, 5 runs, 30 s of clip loading, and every
phase stops at a deadline. Loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import multiprocessing
import os
import random
import secrets
import shutil
import signal
import subprocess
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import psutil
from sqlalchemy import create_engine, func, select

from app.artifacts import artifact_store, served_root
from app.db import make_session_factory, migrate
from app.models import Clip, Episode, EpisodeStatus, Label, Policy, Role, Study
from app.settings import load_settings
from app.web.proxy import find_proxy_binary, nginx_command, write_nginx_config
from app.web.security import create_user
from bench.databases import drop_scratch_database, scratch_database
from bench.doc_sections import publish
from bench.paths import BENCHMARKS_MD
from bench.stats import percentile
from bench.web_server import free_port, start_web_server, start_when_healthy, stop

MAX_PARTICIPANTS = 500
MAX_CLIP_S = 30.0
MAX_CLIENT_PROCESSES = 8
MAX_RUNS = 5
PHASES = ("joins", "answers", "clips")
PHASE_DEADLINE_S = 120.0
BARRIER_TIMEOUT_S = 60.0
SLUG = "bench-study"


def one_address_lab(participants: int) -> dict[str, str]:
    """The settings of a lab whose `participants` share one address: their joins and new
    participants within the throttles' window."""
    allowed = str(2 * participants)
    return {"HUMANLIKE_JOINS_PER_WINDOW": allowed, "HUMANLIKE_PARTICIPANTS_PER_WINDOW": allowed}


def open_study(base_url: str, url: str, data_dir: Path, participants: int, clip_kib: int) -> None:
    """Create the study through the API, give every source two clip rows, open it."""
    engine = create_engine(url)
    sessions = make_session_factory(engine)
    password = secrets.token_urlsafe(12)
    with sessions() as session:
        create_user(session, "bench@example.org", password, Role.EXPERIMENTER)
        policy = Policy(name="bench", game="apple", algorithm="bc", path="policies/bench.pt")
        session.add(policy)
        session.commit()
        policy_id = policy.id
    staff = httpx.Client(base_url=base_url, timeout=30)
    page = staff.get("/login").text
    csrf = page.split('name="csrf_token" value="', 1)[1].split('"', 1)[0]
    staff.post("/login", data={"email": "bench@example.org", "password": password,
                               "csrf_token": csrf})  # fmt: skip
    staff.headers["X-CSRF-Token"] = staff.get("/api/me").json()["csrf_token"]
    body = {
        "slug": SLUG, "title": "Bench", "game": "apple", "design": "single",
        "clip_seconds": 15, "clips_per_source": 2, "practice": False, "seed": 1,
        "target_participants": participants, "completion_code": "BENCH",
        "consent_text": "ok", "instructions": "ok",
        "sources": [{"label": "Human", "kind": "human", "demos": {"source": "human"}},
                    {"label": "Policy", "kind": "policy", "policy": policy_id},
                    {"label": "Bot", "kind": "bot", "bot": "optimal"}],
    }  # fmt: skip
    created = staff.post("/api/studies", json=body)
    assert created.status_code == 201, created.text
    store = artifact_store(load_settings(data_dir=data_dir, database_url=url), engine)
    with sessions() as session:
        study = session.scalars(select(Study).where(Study.name == SLUG)).one()
        for source in study.sources:
            ids = []
            for number in range(2):
                episode = Episode(game="apple", game_version="1", seed=number,
                                  source=source.source, bot_name=source.bot_name,
                                  policy_id=source.policy_id, status=EpisodeStatus.COMPLETED,
                                  score=10.0, steps=450, fps=30)  # fmt: skip
                session.add(episode)
                session.flush()
                ids.append(episode.id)
                token = secrets.token_urlsafe(16)
                stored = store.put_stream(
                    f"clips/{token}.mp4", io.BytesIO(os.urandom(clip_kib * 1024))
                )
                session.add(Clip(token=token, study_id=study.id, source_id=source.id,
                                 episode_id=episode.id, frames=450, path=stored.name,
                                 sha256=stored.sha256))  # fmt: skip
            source.episode_ids = ids
        session.commit()
    opened = staff.post(f"/api/studies/{SLUG}/open")
    assert opened.json().get("status") == "open", opened.text
    staff.close()
    engine.dispose()


def _failure(error: Exception) -> str:
    """A failed request's kind for the report: the exception's class and its first words."""
    return f"{type(error).__name__}: {str(error)[:80]}"


class LeanConnection:
    """One participant's kept-alive HTTP/1.1 connection for `GET`s: their cookies in every
    request, a response read by its `Content-Length` (the server's clip answers and 404s all
    carry one); reconnected, and the request resent once, when the server closed it between
    requests."""

    def __init__(self, base_url: str, cookies: httpx.Cookies) -> None:
        parts = urlsplit(base_url)
        self.host, self.port = parts.hostname or "127.0.0.1", parts.port or 80
        cookie = "; ".join(f"{cookie.name}={cookie.value}" for cookie in cookies.jar)
        self.headers = f"Host: {parts.netloc}\r\nCookie: {cookie}\r\n\r\n"
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None
        self.resent = 0

    async def get(self, path: str) -> tuple[int, bytes]:
        for attempt in range(2):
            try:
                return await self._get(path)
            except (ConnectionError, asyncio.IncompleteReadError):
                await self.close()
                if attempt:
                    raise
                self.resent += 1
        raise AssertionError("unreachable")

    async def _get(self, path: str) -> tuple[int, bytes]:
        if self.reader is None or self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        self.writer.write(f"GET {path} HTTP/1.1\r\n{self.headers}".encode())
        head = await self.reader.readuntil(b"\r\n\r\n")
        status, length, close = int(head[9:12]), None, False
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            name = name.strip().lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"connection":
                close = value.strip().lower() == b"close"
            elif name == b"transfer-encoding":
                raise ValueError("a response without Content-Length")
        body = await self.reader.readexactly(length or 0)
        if close:
            await self.close()
        return status, body

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(OSError):
                await self.writer.wait_closed()
        self.reader = self.writer = None


async def _participants(
    base_url: str, numbers: list[int], clip_s: float, barrier: Any, lean: bool = False
) -> dict[str, Any]:
    """One client process's participants through both phases, on this process's loop; it waits
    at `barrier` after the joins, the answers and the clips, so that every process starts each
    phase together and the parent can read the server's CPU at each boundary."""
    limits = httpx.Limits(max_connections=2, max_keepalive_connections=2)
    clients = [httpx.AsyncClient(base_url=base_url, timeout=30, limits=limits)
               for _ in numbers]  # fmt: skip
    latencies: list[float] = []
    clip_latencies: list[float] = []
    counts = {"sent": 0, "acknowledged": 0, "refused": 0, "failed": 0, "clip_requests": 0,
              "clip_bytes": 0}  # fmt: skip
    failures: Counter[str] = Counter()
    resent: Counter[str] = Counter()
    rng = random.Random(numbers[0] if numbers else 0)
    cpu: dict[str, float] = {}
    wall: dict[str, float] = {}

    async def wait_for_everyone() -> None:
        await asyncio.to_thread(barrier.wait, BARRIER_TIMEOUT_S)

    async def join(client: httpx.AsyncClient) -> dict[str, Any]:
        response = await client.post(f"/api/s/{SLUG}/join", json={"consent": True})
        assert response.status_code == 201, response.text
        return dict(response.json()["assignment"])

    idle_since: dict[int, float] = {}
    resent_idle_s: list[float] = []

    async def send(client: httpx.AsyncClient, kind: str, method: str, url: str,
                   **kwargs: Any) -> httpx.Response:  # fmt: skip
        """The request, resent once when the connection closed before any response came back,
        as browsers resend on a kept-alive connection the server closed meanwhile (the
        server's keep-alive timeout racing the request); the resends are counted by kind."""
        idle_s = time.perf_counter() - idle_since.get(id(client), time.perf_counter())
        try:
            try:
                return await client.request(method, url, **kwargs)
            except (httpx.RemoteProtocolError, httpx.ReadError) as error:
                resent[f"{kind} {_failure(error)}"] += 1
                resent_idle_s.append(idle_s)
                return await client.request(method, url, **kwargs)
        finally:
            idle_since[id(client)] = time.perf_counter()

    async def answer_all(client: httpx.AsyncClient, assignment: dict[str, Any]) -> None:
        for item in assignment["items"]:
            await asyncio.sleep(rng.uniform(1.0, 3.0))
            body = {"item": item["item"], "answer": rng.choice(["human", "machine"]),
                    "comment": "", "response_ms": 900, "watched_ms": 15000}  # fmt: skip
            counts["sent"] += 1
            start = time.perf_counter()
            try:
                response = await send(client, "answer", "POST", f"/api/s/{SLUG}/answers",
                                      json=body)  # fmt: skip
            except httpx.HTTPError as error:
                counts["failed"] += 1
                failures[f"answer {_failure(error)}"] += 1
                continue
            if response.status_code == 201:
                latencies.append((time.perf_counter() - start) * 1000)
                counts["acknowledged"] += 1
            else:
                counts["refused"] += 1
                failures[f"answer HTTP {response.status_code}"] += 1

    async def load_clips(client: httpx.AsyncClient, assignment: dict[str, Any], end: float) -> None:
        addresses = [address for item in assignment["items"] for address in item["clips"]]
        index = 0
        while time.perf_counter() < end:
            start = time.perf_counter()
            counts["clip_requests"] += 1
            try:
                response = await send(client, "clip", "GET", addresses[index % len(addresses)])
            except httpx.HTTPError as error:
                failures[f"clip {_failure(error)}"] += 1
                continue
            finally:
                index += 1
            if response.status_code == 200:
                counts["clip_bytes"] += len(response.content)
                clip_latencies.append((time.perf_counter() - start) * 1000)
            else:
                failures[f"clip HTTP {response.status_code}"] += 1

    async def load_clips_lean(
        client: httpx.AsyncClient, assignment: dict[str, Any], end: float
    ) -> None:
        addresses = [address for item in assignment["items"] for address in item["clips"]]
        connection = LeanConnection(base_url, client.cookies)
        index = 0
        try:
            while time.perf_counter() < end:
                start = time.perf_counter()
                counts["clip_requests"] += 1
                try:
                    status, body = await connection.get(addresses[index % len(addresses)])
                except (OSError, ValueError, asyncio.IncompleteReadError) as error:
                    failures[f"clip {_failure(error)}"] += 1
                    continue
                finally:
                    index += 1
                if status == 200:
                    counts["clip_bytes"] += len(body)
                    clip_latencies.append((time.perf_counter() - start) * 1000)
                else:
                    failures[f"clip HTTP {status}"] += 1
        finally:
            if connection.resent:
                resent["clip connection closed between requests"] += connection.resent
            await connection.close()

    async def phase(name: str, work: Any) -> Any:
        cpu0, wall0 = time.process_time(), time.perf_counter()
        result = await asyncio.wait_for(work, PHASE_DEADLINE_S)
        cpu[name], wall[name] = time.process_time() - cpu0, time.perf_counter() - wall0
        await wait_for_everyone()
        return result

    try:
        assignments = await phase("joins", asyncio.gather(*map(join, clients)))
        pairs = list(zip(clients, assignments, strict=True))
        await phase("answers", asyncio.gather(*(answer_all(c, a) for c, a in pairs)))
        end = time.perf_counter() + clip_s
        loader = load_clips_lean if lean else load_clips
        await phase("clips", asyncio.gather(*(loader(c, a, end) for c, a in pairs)))
    finally:
        await asyncio.gather(*(client.aclose() for client in clients))
    return {**counts, "latencies": latencies, "clip_latencies": clip_latencies,
            "failures": dict(failures), "resent": dict(resent), "resent_idle_s": resent_idle_s,
            "cpu": cpu, "wall": wall}  # fmt: skip


def client_process(
    base_url: str, numbers: list[int], clip_s: float, barrier: Any, results: Any,
    lean: bool = False,
) -> None:  # fmt: skip
    """A client process: its participants on its own asyncio loop; its results on `results`."""
    try:
        results.put(asyncio.run(_participants(base_url, numbers, clip_s, barrier, lean)))
    except BaseException as error:
        barrier.abort()
        results.put({"error": repr(error)})
        raise


def _cpu_seconds(processes: list[psutil.Process]) -> float:
    total = 0.0
    for process in processes:
        times = process.cpu_times()
        total += float(times.user + times.system)
    return total


def start_profiler(pid: int, out: Path) -> subprocess.Popen[bytes]:
    """py-spy sampling every thread of process `pid` (waits included) into `out`, py-spy's
    raw collapsed stacks, until it is interrupted."""
    py_spy = shutil.which("py-spy")
    if py_spy is None:
        raise SystemExit("--profile needs py-spy on PATH (pip install py-spy)")
    out.parent.mkdir(parents=True, exist_ok=True)
    command = [py_spy, "record", "--pid", str(pid), "--idle", "--nonblocking", "--rate", "50",
               "--format", "raw", "--output", str(out)]  # fmt: skip
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def run_participants(
    base_url: str,
    server: list[psutil.Process],
    count: int,
    clip_s: float,
    processes: int,
    profile: Path | None = None,
    lean: bool = False,
) -> dict[str, Any]:
    """`count` participants spread over `processes` client processes; the merged figures.
    With `profile`, the server is sampled by py-spy through the answers phase into that file."""
    context = multiprocessing.get_context("spawn")
    barrier = context.Barrier(processes + 1)
    results = context.Queue()
    shares = [list(range(count))[index::processes] for index in range(processes)]
    workers = [context.Process(target=client_process,
                               args=(base_url, share, clip_s, barrier, results, lean))
               for share in shares]  # fmt: skip
    for worker in workers:
        worker.start()
    server_cpu: dict[str, float] = {}
    server_cpu_s: dict[str, float] = {}
    try:
        marks = []
        profiler = None
        for name in PHASES:
            barrier.wait(PHASE_DEADLINE_S + BARRIER_TIMEOUT_S)
            marks.append((_cpu_seconds(server), time.perf_counter()))
            if profiler is not None:
                stop(profiler, 30, signal.SIGINT)
                profiler = None
            if name == "joins" and profile is not None:
                profiler = start_profiler(server[0].pid, profile)
        # The joins phase starts when the workers are up: its server CPU is not reported.
        for name, (cpu0, wall0), (cpu1, wall1) in zip(
            PHASES[1:], marks[:-1], marks[1:], strict=True
        ):
            server_cpu[name] = (cpu1 - cpu0) / (wall1 - wall0)
            server_cpu_s[name] = cpu1 - cpu0
        parts = [results.get(timeout=BARRIER_TIMEOUT_S) for _ in workers]
    finally:
        for worker in workers:
            worker.join(timeout=10)
            if worker.is_alive():
                worker.terminate()
    errors = [part["error"] for part in parts if "error" in part]
    if errors:
        raise SystemExit(f"a client process failed: {errors[0]}")
    merged: dict[str, Any] = {key: sum(part[key] for part in parts)
                              for key in ("sent", "acknowledged", "refused", "failed",
                                          "clip_requests", "clip_bytes")}  # fmt: skip
    latencies = [value for part in parts for value in part["latencies"]]
    clip_latencies = [value for part in parts for value in part["clip_latencies"]]
    failures: Counter[str] = Counter()
    resent: Counter[str] = Counter()
    for part in parts:
        failures.update(part["failures"])
        resent.update(part["resent"])
    resent_idle_s = sorted(value for part in parts for value in part["resent_idle_s"])
    clips_s = max(part["wall"]["clips"] for part in parts)
    return {
        **merged,
        "failures": dict(failures),
        "resent": dict(resent),
        "resent_idle_s": [round(value, 1) for value in resent_idle_s],
        "p50": percentile(latencies, 50),
        "p99": percentile(latencies, 99),
        "max": max(latencies, default=float("nan")),
        "clip_mb_s": merged["clip_bytes"] / clips_s / 1e6,
        "clip_req_s": len(clip_latencies) / clips_s,
        "clip_p50": percentile(clip_latencies, 50),
        "clip_p99": percentile(clip_latencies, 99),
        "clip_errors": merged["clip_requests"] - len(clip_latencies),
        "server_cpu": server_cpu,
        "server_cpu_ms_per_answer": server_cpu_s["answers"] * 1000 / max(1, merged["sent"]),
        "client_cpu": {
            name: sum(part["cpu"][name] for part in parts) / max(p["wall"][name] for p in parts)
            for name in PHASES[1:]
        },
    }


def start_proxy(data_dir: Path, url: str, upstream: str) -> tuple[subprocess.Popen[bytes], str]:
    """nginx in front of the web process at `upstream`, configured as `humanlike run` does
    (`app.web.proxy`, its internal location over the host's artifact files); its process and
    URL once `/healthz` answers through it."""
    port = free_port()
    settings = load_settings(data_dir=data_dir, database_url=url)
    host, upstream_port = upstream.removeprefix("http://").rsplit(":", 1)
    config = write_nginx_config(
        data_dir, "127.0.0.1", port, [(host, int(upstream_port))], served_root(settings)
    )
    binary = find_proxy_binary(settings.proxy_binary)
    base_url = f"http://127.0.0.1:{port}"
    command = nginx_command(binary, config)
    return start_when_healthy(
        command, os.environ.copy(), data_dir / "proxy.log", base_url, 30
    ), base_url


def measure(
    backend: str,
    participants: int,
    clip_s: float,
    clip_kib: int,
    processes: int,
    keep_log: Path | None = None,
    profile: Path | None = None,
    proxy: bool = False,
    lean: bool = False,
) -> dict[str, Any]:
    """One run on `backend` (behind nginx with `proxy`); the server's log is copied to
    `keep_log` when given, and the server's answers phase is profiled into `profile` when
    given."""
    with tempfile.TemporaryDirectory(prefix="bench-study-") as directory:
        data_dir = Path(directory)
        url = scratch_database(backend, data_dir)
        try:
            migrate(url)
            # Every participant comes from 127.0.0.1, as a lab behind one address would: the
            # per-address throttles are raised past the participants (docs/study.md).
            behind = {"HUMANLIKE_ACCEL_REDIRECT": "true", "HUMANLIKE_TRUSTED_PROXIES": "127.0.0.1"}
            extra = {**one_address_lab(participants), **(behind if proxy else {})}
            process, base_url = start_web_server(data_dir, url, extra)
            nginx = start_proxy(data_dir, url, base_url) if proxy else None
            try:
                server = [psutil.Process(process.pid)]
                if nginx is not None:
                    base_url = nginx[1]
                    server += [
                        psutil.Process(nginx[0].pid),
                        *psutil.Process(nginx[0].pid).children(),
                    ]
                open_study(base_url, url, data_dir, participants, clip_kib)
                load0 = os.getloadavg()[0]
                result = run_participants(
                    base_url, server, participants, clip_s, processes, profile, lean
                )
                result["load"] = (load0, os.getloadavg()[0])
                engine = create_engine(url)
                with engine.connect() as connection:
                    stored = connection.execute(select(func.count()).select_from(Label)).scalar()
                engine.dispose()
                result["stored"] = int(stored or 0)
                result["lost"] = result["acknowledged"] - result["stored"]
            finally:
                if nginx is not None:
                    stop(nginx[0], 20)
                stop(process, 20)
                if keep_log is not None:
                    keep_log.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(data_dir / "server.log", keep_log)
        finally:
            drop_scratch_database(url)
    return result


def report(
    rows: list[tuple[str, dict[str, Any]]], participants: int, clip_kib: int, processes: int
) -> str:
    loads = [value for _, row in rows for value in row["load"]]
    lines = [
        f"`python -m bench.perf.study --participants {participants} --write` on "
        f"{os.cpu_count()} cores, run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"load average {min(loads):.1f}–{max(loads):.1f} (other work beside it). One web "
        "process as `humanlike run` starts it (rows marked nginx: behind nginx, `--proxy`, "
        "clips sent by nginx on the web process's `X-Accel-Redirect`, the server's CPU the web "
        "process's and nginx's together); the participants are httpx clients in "
        f"{processes} client processes, each with its own asyncio loop (their CPU, in cores, "
        "beside the server's: both share the machine). Each participant answers 6 items, one "
        "every 1–3 s; then all of them load their clips whole, one after another "
        f"({clip_kib} KiB files, the size of a 15 s Apple clip). One row per run.",
        "",
        "| database | answers acknowledged / sent | lost | answer p50 | p99 | max "
        "| server CPU (answers) | server CPU per answer | clients' CPU (answers) | clip bytes/s "
        "| clip requests/s | clip p50 | clip p99 | clip errors | server CPU (clips) "
        "| clients' CPU (clips) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for backend, row in rows:
        lines.append(
            f"| {backend} | {row['acknowledged']} / {row['sent']} | {row['lost']} "
            f"| {row['p50']:.0f} ms | {row['p99']:.0f} ms | {row['max']:.0f} ms "
            f"| {row['server_cpu']['answers']:.2f} | {row['server_cpu_ms_per_answer']:.1f} ms "
            f"| {row['client_cpu']['answers']:.2f} "
            f"| {row['clip_mb_s']:.1f} MB/s "
            f"| {row['clip_req_s']:.0f} | {row['clip_p50']:.0f} ms | {row['clip_p99']:.0f} ms "
            f"| {row['clip_errors']} | {row['server_cpu']['clips']:.2f} "
            f"| {row['client_cpu']['clips']:.2f} |"
        )
    failures: Counter[str] = Counter()
    resent: Counter[str] = Counter()
    for _, row in rows:
        failures.update(row["failures"])
        resent.update(row["resent"])
    lines += ["", "Failed or refused requests over these runs (after one resend): " + (
        "; ".join(f"{kind} × {number}" for kind, number in failures.most_common()) or "none"
    ) + ". Resent once, as a browser resends on a kept-alive connection that the server "
        "closed as the request went out: " + (
        "; ".join(f"{kind} × {number}" for kind, number in resent.most_common()) or "none"
    ) + "."]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=200)
    parser.add_argument("--backends", nargs="+", default=["sqlite", "postgresql"])
    parser.add_argument("--clip-s", type=float, default=10.0)
    parser.add_argument("--clip-kib", type=int, default=25)
    parser.add_argument("--client-processes", type=int, default=2)
    parser.add_argument("--runs", type=int, default=2, help="runs of each backend")
    parser.add_argument("--write", action="store_true", help="write docs/benchmarks.md")
    parser.add_argument(
        "--proxy", action="store_true", help="the web process behind nginx (PostgreSQL only)"
    )
    parser.add_argument(
        "--lean-clients",
        action="store_true",
        help="load the clips on one lean kept-alive connection per participant, not httpx",
    )
    parser.add_argument("--logs", type=Path, help="keep each run's server log in this folder")
    parser.add_argument(
        "--profile",
        type=Path,
        help="profile the server's answers phase with py-spy into this folder",
    )
    args = parser.parse_args(argv)
    participants = min(args.participants, MAX_PARTICIPANTS)
    clip_s = min(args.clip_s, MAX_CLIP_S)
    processes = max(1, min(args.client_processes, MAX_CLIENT_PROCESSES, participants))
    rows = []
    for run in range(max(1, min(args.runs, MAX_RUNS))):
        for backend in args.backends:
            log = args.logs / f"{backend}-{run + 1}.log" if args.logs else None
            profile = args.profile / f"{backend}-{run + 1}.txt" if args.profile else None
            if args.proxy and backend != "postgresql":
                raise SystemExit("--proxy runs on PostgreSQL only: --backends postgresql")
            row = measure(backend, participants, clip_s, args.clip_kib, processes, log, profile,
                          args.proxy, args.lean_clients)  # fmt: skip
            name = f"{backend}, nginx" if args.proxy else backend
            rows.append((f"{name}, lean clients" if args.lean_clients else name, row))
            print(backend, {k: round(v, 2) if isinstance(v, float) else v
                            for k, v in row.items()}, flush=True)  # fmt: skip
    text_ = report(rows, participants, args.clip_kib, processes)
    publish(BENCHMARKS_MD, "Study", text_, write=args.write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
