"""Two hosts on one PostgreSQL and nothing else shared: each "host" is a web process with its own
data directory (no shared disk) on its own port, host B with a worker beside it.

The worker on host B trains a policy and records and renders a study's clips; on host A an admin
watches that policy play and downloads its file, participants get the study's clips and answer;
a game on host B's web process goes on on host A (rebuilt by replay) after host B's web process
is SIGKILLed, with no step lost twice or doubled; and the participant limit counts both hosts'
creations together. Nothing of it reaches host A's disk but its read cache."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
from sqlalchemy import Engine, create_engine, select, text
from websockets.asyncio.client import connect

from app.models import Clip, Role, Study
from app.play import protocol
from app.play.client import PlayClient, create_participant
from tests.conftest import (
    Account,
    LiveServer,
    add_account,
    create_postgres_database,
    drop_postgres_database,
    log_in,
    play_for,
    start_server,
)
from tests.worker_support import running_worker

PARTICIPANTS_PER_WINDOW = 4
PARTICIPANTS_WINDOW_S = 8.0
JOB_TIMEOUT_S = 300.0
OPEN_TIMEOUT_S = 400.0
RESUME_TIMEOUT_S = 10.0
"""How long a resume on host A is retried: the dead host's heartbeat goes stale within 5 s."""


@dataclass
class Hosts:
    a: LiveServer
    b: LiveServer
    engine: Engine
    database_url: str


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hosts]:
    tmp = tmp_path_factory.mktemp("two-hosts")
    database_url = create_postgres_database()
    env = {
        "HUMANLIKE_PARTICIPANTS_PER_WINDOW": str(PARTICIPANTS_PER_WINDOW),
        "HUMANLIKE_PARTICIPANTS_WINDOW_S": str(PARTICIPANTS_WINDOW_S),
        "HUMANLIKE_PLAY_RESUME_TIMEOUT_S": "60",
    }
    a = start_server(tmp / "host-a", env=env, database_url=database_url)
    b = start_server(tmp / "host-b", env=env, database_url=database_url)
    engine = create_engine(database_url)
    try:
        yield Hosts(a, b, engine, database_url)
    finally:
        a.stop()
        b.stop()
        engine.dispose()
        drop_postgres_database(database_url)


def staff(server: LiveServer, account: Account) -> httpx.Client:
    client = httpx.Client(base_url=server.base_url, timeout=60)
    log_in(client, account)
    return client


def run_job(client: httpx.Client, kind: str, params: dict[str, Any]) -> dict[str, Any]:
    """Submit a job on `client`'s host and wait until it has run (on the only worker: host B's)."""
    created = client.post("/api/jobs", json={"kind": kind, "params": params})
    assert created.status_code == 201, created.text
    job_id = created.json()["id"]
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while time.monotonic() < deadline:
        job = client.get(f"/api/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            assert job["status"] == "succeeded", job
            return dict(job["result"])
        time.sleep(0.5)
    pytest.fail(f"job {job_id} ({kind}) still {job['status']} after {JOB_TIMEOUT_S:.0f} s")


def watch_frames(server: LiveServer, client: httpx.Client, policy_id: int) -> int:
    """Watch the policy play on `server` over its watch socket; the frames seen before stopping."""

    async def scenario() -> int:
        cookie = "; ".join(f"{name}={value}" for name, value in client.cookies.items())
        url = server.base_url.replace("http://", "ws://") + "/ws/watch/apple"
        async with connect(url, additional_headers={"Cookie": cookie}) as socket:
            await socket.send(protocol.dumps({"type": "watch", "policy": policy_id, "seed": 3}))
            first = json.loads(await socket.recv())
            assert first["type"] == "episode", first
            frames = 0
            while frames < 5:
                message = await socket.recv()
                if isinstance(message, bytes):
                    frames += 1
                    seq = protocol.unpack_header(message)[0]
                    await socket.send(protocol.dumps({"type": "ack", "seq": seq}))
            await socket.send(protocol.dumps({"type": "stop"}))
            return frames

    return asyncio.run(scenario())


def participant_limit_counts_both_hosts(hosts: Hosts) -> None:
    answers = []
    for attempt in range(PARTICIPANTS_PER_WINDOW + 2):
        server = (hosts.a, hosts.b)[attempt % 2]
        answers.append(
            httpx.post(f"{server.base_url}/api/participants", json={"consent": True}).status_code
        )
    assert answers == [201] * PARTICIPANTS_PER_WINDOW + [429, 429], answers
    time.sleep(PARTICIPANTS_WINDOW_S + 0.5)


def open_study_through_host_b_worker(client: httpx.Client, policy_id: int) -> None:
    body = {
        "slug": "two-hosts", "title": "Two hosts", "game": "apple", "design": "single",
        "clip_seconds": 1, "clips_per_source": 1, "practice": False, "seed": 5,
        "target_participants": 10, "completion_code": "TWOHOSTS",
        "consent_text": "ok", "instructions": "Watch, then say who played.",
        "sources": [{"label": "Trained", "kind": "policy", "policy": policy_id},
                    {"label": "Scripted", "kind": "bot", "bot": "optimal"}],
    }  # fmt: skip
    created = client.post("/api/studies", json=body)
    assert created.status_code == 201, created.text
    deadline = time.monotonic() + OPEN_TIMEOUT_S
    while time.monotonic() < deadline:
        step = client.post("/api/studies/two-hosts/open")
        assert step.status_code in (200, 202), step.text
        if step.json().get("status") == "open":
            return
        time.sleep(1.0)
    pytest.fail(f"the study did not open within {OPEN_TIMEOUT_S:.0f} s: {step.text}")


async def resume_on(server: LiveServer, token: str, episode_id: str) -> tuple[PlayClient, Any]:
    client = await PlayClient.connect(server.base_url, "apple", token)
    deadline = time.monotonic() + RESUME_TIMEOUT_S
    while True:
        answer = await client.resume(episode_id)
        if answer["type"] == "episode" or answer.get("code") != "unknown_episode":
            return client, answer
        if time.monotonic() > deadline:
            return client, answer
        await asyncio.sleep(0.25)


def step_indices(engine: Engine, episode_id: str) -> list[int]:
    with engine.connect() as connection:
        rows = connection.execute(
            text('SELECT "index" FROM steps WHERE episode_id = :id ORDER BY "index"'),
            {"id": episode_id},
        )
        return [row[0] for row in rows]


def test_two_hosts_share_everything_through_the_database(hosts: Hosts) -> None:
    # The participant limit: host A's and host B's creations are counted together.
    participant_limit_counts_both_hosts(hosts)

    admin = add_account(hosts.engine, "admin@two-hosts.example", Role.ADMIN)
    experimenter = add_account(hosts.engine, "exp@two-hosts.example", Role.EXPERIMENTER)
    with running_worker(hosts.b):
        on_b = staff(hosts.b, admin)
        run_job(on_b, "record_demos", {"bot": "humanlike", "episodes": 2})
        trained = run_job(on_b, "train_student", {"game": "apple", "demos": {"source": "bot"},
                                                   "epochs": 2, "timing_episodes": 0})  # fmt: skip
        policy_id = int(trained["policy"])

        # Host A's admin downloads and watches the policy host B's worker trained.
        on_a = staff(hosts.a, admin)
        download = on_a.get(f"/console/policies/{policy_id}/file")
        assert download.status_code == 200 and len(download.content) > 1000
        assert watch_frames(hosts.a, on_a, policy_id) == 5

        # Host A's experimenter opens a study whose clips host B's worker records and renders.
        open_study_through_host_b_worker(staff(hosts.a, experimenter), policy_id)

    with hosts.engine.connect() as connection:
        study_id = connection.scalar(select(Study.id).where(Study.name == "two-hosts"))
        clips = {row.token: row.sha256 for row in connection.execute(
            select(Clip.token, Clip.sha256).where(Clip.study_id == study_id))}  # fmt: skip
    assert len(clips) == 2
    # Host A's participants get those clips and answer.
    person = httpx.Client(base_url=hosts.a.base_url, timeout=60)
    assert person.get("/s/two-hosts?PROLIFIC_PID=p1").status_code == 200
    joined = person.post("/api/s/two-hosts/join", json={"consent": True})
    assert joined.status_code in (200, 201), joined.text
    for item in joined.json()["assignment"]["items"]:
        for address in item["clips"]:
            clip = person.get(address)
            assert clip.status_code == 200
            assert hashlib.sha256(clip.content).hexdigest() in clips.values()
        answer = {"item": item["item"], "answer": "machine", "comment": "", "response_ms": 800,
                  "watched_ms": 1000}  # fmt: skip
        assert person.post("/api/s/two-hosts/answers", json=answer).status_code == 201
    # Nothing on host A's disk but its read cache: no artifact directory was written there.
    assert not (hosts.a.data_dir / "artifacts" / "clips").exists()
    assert not (hosts.a.data_dir / "artifacts" / "policies").exists()
    cached = {path.name for path in (hosts.a.data_dir / "artifact-cache" / "objects").iterdir()}
    assert set(clips.values()) <= cached

    # A game on host B's web process, which is SIGKILLed: the player resumes on host A.
    async def scenario() -> dict[str, Any]:
        token = create_participant(hosts.b.base_url)
        player = await PlayClient.connect(hosts.b.base_url, "apple", token)
        episode = await player.start(seed=11)
        await play_for(player, 2.0)
        killed_at = time.monotonic()
        os.kill(hosts.b.process.pid, signal.SIGKILL)
        await player.wait_closed()
        again, answer = await resume_on(hosts.a, token, episode["episode"])
        await play_for(again, 1.0)
        await again.send({"type": "stop"})
        end = await again.next_message("end")
        await again.close()
        old_enough = max(f.step for f in player.frames if f.received_at <= killed_at - 1.0)
        return {"episode": episode["episode"], "answer": answer, "end": end,
                "old_enough": old_enough, "first_after": again.frames[0]}  # fmt: skip

    outcome = asyncio.run(scenario())
    answer = outcome["answer"]
    assert answer["type"] == "episode", answer
    # Every step the player saw a second before the kill is kept (it played 2 s).
    assert answer["step"] >= outcome["old_enough"] > 0
    assert outcome["first_after"].step == answer["step"]
    steps = outcome["end"]["steps"]
    deadline = time.monotonic() + 10
    while step_indices(hosts.engine, outcome["episode"]) != list(range(steps)):
        assert time.monotonic() < deadline, "the resumed game's steps are not 0..n-1 once each"
        time.sleep(0.2)
