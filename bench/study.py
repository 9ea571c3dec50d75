"""Study benchmark: many participants answering and loading clips against one web process.

    python -m bench.study [--participants 200] [--backends sqlite postgresql] [--write]

For each backend it starts the web service as `humanlike run` starts it (`python -m
app.web.server`, a freshly migrated database: a SQLite file in a temporary directory, or a new
PostgreSQL database on `HUMANLIKE_TEST_POSTGRES_URL`, default
`postgresql+psycopg://postgres@127.0.0.1:5432/test`, dropped afterwards), creates and opens a
study of three sources with two clips each (clip rows over files of `--clip-kib` random bytes,
the size of a 15 s Apple clip; the server only streams them), then runs two phases, each
participant with its own HTTP client (its cookie) on one asyncio loop in this process:

- answers: `--participants` join at once, then each answers its six items, waiting a uniform
  1–3 s before each answer. Reported: the answer's latency (send to 201) p50 / p99 / max, the
  answers sent, refused or failed, and lost (sent and acknowledged but not in the database).
- clips: the same participants fetch their clips whole, one after another, for `--clip-s`
  seconds; reported: clip bytes served per second and requests per second, and the clip
  request's latency p50 / p99.

Also the server's CPU (CPU seconds / wall seconds) per phase and the machine's load average.
Bounded: at most 500 participants, 30 s of clip loading, and every phase stops at a deadline.
Loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import secrets
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
from sqlalchemy import create_engine, func, select, text
from sqlalchemy.engine import make_url

from app.db import make_session_factory, migrate
from app.models import Clip, Episode, EpisodeStatus, Label, Policy, Role, Study
from app.web.security import create_user
from bench.doc_sections import replace_section
from bench.web_server import start_web_server

MAX_PARTICIPANTS = 500
MAX_CLIP_S = 30.0
POSTGRES_ADMIN = os.environ.get(
    "HUMANLIKE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
SLUG = "bench-study"


def database(backend: str, data_dir: Path) -> str:
    if backend == "sqlite":
        return f"sqlite:///{data_dir / 'humanlike.db'}"
    name = f"humanlike_bench_{uuid.uuid4().hex[:10]}"
    admin = create_engine(POSTGRES_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return make_url(POSTGRES_ADMIN).set(database=name).render_as_string(hide_password=False)


def drop_database(url: str) -> None:
    if not url.startswith("postgresql"):
        return
    admin = create_engine(POSTGRES_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)'))
    admin.dispose()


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
    (data_dir / "artifacts" / "clips").mkdir(parents=True, exist_ok=True)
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
                path = data_dir / "artifacts" / "clips" / f"{token}.mp4"
                path.write_bytes(os.urandom(clip_kib * 1024))
                session.add(Clip(token=token, study_id=study.id, source_id=source.id,
                                 episode_id=episode.id, frames=450,
                                 path=f"clips/{token}.mp4"))  # fmt: skip
            source.episode_ids = ids
        session.commit()
    opened = staff.post(f"/api/studies/{SLUG}/open")
    assert opened.json().get("status") == "open", opened.text
    staff.close()
    engine.dispose()


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


async def run_participants(base_url: str, count: int, clip_s: float) -> dict[str, Any]:
    limits = httpx.Limits(max_connections=2, max_keepalive_connections=2)
    clients = [httpx.AsyncClient(base_url=base_url, timeout=30, limits=limits)
               for _ in range(count)]  # fmt: skip
    latencies: list[float] = []
    counts = {"sent": 0, "acknowledged": 0, "refused": 0, "failed": 0, "clip_errors": 0}
    rng = random.Random(1)

    async def join(client: httpx.AsyncClient) -> dict[str, Any]:
        response = await client.post(f"/api/s/{SLUG}/join", json={"consent": True})
        assert response.status_code == 201, response.text
        return dict(response.json()["assignment"])

    async def answer_all(client: httpx.AsyncClient, assignment: dict[str, Any]) -> None:
        for item in assignment["items"]:
            await asyncio.sleep(rng.uniform(1.0, 3.0))
            body = {"item": item["item"], "answer": rng.choice(["human", "machine"]),
                    "comment": "", "response_ms": 900, "watched_ms": 15000}  # fmt: skip
            counts["sent"] += 1
            start = time.perf_counter()
            try:
                response = await client.post(f"/api/s/{SLUG}/answers", json=body)
            except httpx.HTTPError:
                counts["failed"] += 1
                continue
            if response.status_code == 201:
                latencies.append((time.perf_counter() - start) * 1000)
                counts["acknowledged"] += 1
            else:
                counts["refused"] += 1

    clip_latencies: list[float] = []
    clip_bytes = 0

    async def load_clips(client: httpx.AsyncClient, assignment: dict[str, Any], end: float) -> None:
        nonlocal clip_bytes
        addresses = [address for item in assignment["items"] for address in item["clips"]]
        index = 0
        while time.perf_counter() < end:
            start = time.perf_counter()
            try:
                response = await client.get(addresses[index % len(addresses)])
            except httpx.HTTPError:
                counts["clip_errors"] += 1
                continue
            if response.status_code == 200:
                clip_bytes += len(response.content)
                clip_latencies.append((time.perf_counter() - start) * 1000)
            index += 1

    try:
        assignments = await asyncio.wait_for(asyncio.gather(*map(join, clients)), 120)
        answers_start = time.perf_counter()
        await asyncio.wait_for(
            asyncio.gather(*(answer_all(c, a) for c, a in zip(clients, assignments, strict=True))),
            120,
        )
        answers_s = time.perf_counter() - answers_start
        clips_start = time.perf_counter()
        end = clips_start + clip_s
        await asyncio.wait_for(
            asyncio.gather(
                *(load_clips(c, a, end) for c, a in zip(clients, assignments, strict=True))
            ),
            clip_s + 60,
        )
        clips_s = time.perf_counter() - clips_start
    finally:
        await asyncio.gather(*(client.aclose() for client in clients))
    return {
        **counts,
        "answers_s": answers_s,
        "p50": percentile(latencies, 50),
        "p99": percentile(latencies, 99),
        "max": max(latencies, default=float("nan")),
        "clip_mb_s": clip_bytes / clips_s / 1e6,
        "clip_req_s": len(clip_latencies) / clips_s,
        "clip_p50": percentile(clip_latencies, 50),
        "clip_p99": percentile(clip_latencies, 99),
        "clips_s": clips_s,
    }


def measure(backend: str, participants: int, clip_s: float, clip_kib: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench-study-") as directory:
        data_dir = Path(directory)
        url = database(backend, data_dir)
        try:
            migrate(url)
            process, base_url = start_web_server(data_dir, url)
            try:
                open_study(base_url, url, data_dir, participants, clip_kib)
                server = psutil.Process(process.pid)
                cpu0, wall0 = server.cpu_times(), time.perf_counter()
                load0 = os.getloadavg()[0]
                result = asyncio.run(run_participants(base_url, participants, clip_s))
                cpu1, wall1 = server.cpu_times(), time.perf_counter()
                result["server_cpu"] = (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / (
                    wall1 - wall0
                )
                result["load"] = (load0, os.getloadavg()[0])
                engine = create_engine(url)
                with engine.connect() as connection:
                    stored = connection.execute(select(func.count()).select_from(Label)).scalar()
                engine.dispose()
                result["stored"] = int(stored or 0)
                result["lost"] = result["acknowledged"] - result["stored"]
            finally:
                process.terminate()
                process.wait(timeout=20)
        finally:
            drop_database(url)
    return result


def report(rows: dict[str, dict[str, Any]], participants: int, clip_kib: int) -> str:
    loads = [value for row in rows.values() for value in row["load"]]
    lines = [
        f"`python -m bench.study --participants {participants} --write` on "
        f"{os.cpu_count()} cores, run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"load average {min(loads):.1f}–{max(loads):.1f} (other work beside it). One web "
        "process as `humanlike run` starts it; the participants are httpx clients on one "
        "asyncio loop in the bench process (their CPU shares the machine). Each participant "
        "answers 6 items, one every 1–3 s; then all of them load their clips whole, one after "
        f"another ({clip_kib} KiB files, the size of a 15 s Apple clip).",
        "",
        "| database | answers acknowledged / sent | lost | answer p50 | p99 | max | server CPU "
        "| clip bytes/s | clip requests/s | clip p50 | clip p99 | clip errors |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for backend, row in rows.items():
        lines.append(
            f"| {backend} | {row['acknowledged']} / {row['sent']} | {row['lost']} "
            f"| {row['p50']:.0f} ms | {row['p99']:.0f} ms | {row['max']:.0f} ms "
            f"| {row['server_cpu']:.2f} | {row['clip_mb_s']:.1f} MB/s "
            f"| {row['clip_req_s']:.0f} | {row['clip_p50']:.0f} ms | {row['clip_p99']:.0f} ms "
            f"| {row['clip_errors']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=200)
    parser.add_argument("--backends", nargs="+", default=["sqlite", "postgresql"])
    parser.add_argument("--clip-s", type=float, default=10.0)
    parser.add_argument("--clip-kib", type=int, default=25)
    parser.add_argument("--write", action="store_true", help="write docs/benchmarks.md")
    args = parser.parse_args(argv)
    participants = min(args.participants, MAX_PARTICIPANTS)
    clip_s = min(args.clip_s, MAX_CLIP_S)
    rows = {}
    for backend in args.backends:
        rows[backend] = measure(backend, participants, clip_s, args.clip_kib)
        print(backend, {k: round(v, 2) if isinstance(v, float) else v
                        for k, v in rows[backend].items()}, flush=True)  # fmt: skip
    text_ = report(rows, participants, args.clip_kib)
    print(text_)
    if args.write:
        replace_section("docs/benchmarks.md", "Study", text_, "Benchmarks")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
