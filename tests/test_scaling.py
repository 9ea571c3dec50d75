"""Several web processes behind the real proxy: `humanlike run --web-processes 2` (nginx and two
uvicorn processes on one PostgreSQL database), started once for the module.

Sockets through the proxy without per-message deflate; a participant's dropped socket resumes
in memory on the process that holds the game (the proxy's participant hash); a SIGKILLed web
process's player resumes on the other process by replay, losing at most the last recorder batch
and recording no step twice, while the other process's player plays on untouched, and the
killed process, started again, leaves the live process's episodes alone; two processes record
concurrent games with no lost or duplicated step. And the refusals: SQLite or no nginx with
more than one web process."""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import Engine, create_engine, text
from websockets.asyncio.client import connect

from app.play.client import PlayClient, create_participant
from app.settings import Settings
from tests.conftest import (
    PROJECT_ROOT,
    TEST_SECRET_KEY,
    create_postgres_database,
    drop_postgres_database,
    form_csrf_token,
    free_port,
    play_for,
)

START_TIMEOUT_S = 120.0
WEB_LINE = re.compile(r"^web process (\d+): pid (\d+) on 127\.0\.0\.1:(\d+)$", re.MULTILINE)
RESUME_RETRIES = 8
RESUME_RETRY_S = 0.25


@dataclass
class Tier:
    """The running `humanlike run --web-processes 2`: its URL, database and output."""

    base_url: str
    process: subprocess.Popen[bytes]
    output_path: Path
    engine: Engine

    def output(self) -> str:
        return self.output_path.read_text(errors="replace")

    def web_processes(self) -> dict[int, tuple[int, int]]:
        """Web process number → (pid, port), the latest start of each."""
        return {int(n): (int(pid), int(port)) for n, pid, port in WEB_LINE.findall(self.output())}

    def owner_pid(self, episode_id: str, timeout_s: float = 10.0) -> int:
        """The pid of the process that owns the episode (its row is written within a recorder
        batch of the start)."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self.engine.connect() as connection:
                pid = connection.execute(
                    text(
                        "SELECT i.pid FROM episodes e JOIN server_instances i "
                        "ON i.id = e.server_instance WHERE e.id = :id"
                    ),
                    {"id": episode_id},
                ).scalar()
            if pid is not None:
                return int(pid)
            if time.monotonic() > deadline:
                pytest.fail(f"episode {episode_id} has no live owner after {timeout_s:.0f} s")
            time.sleep(0.05)

    def episode(self, episode_id: str) -> Any:
        with self.engine.connect() as connection:
            return connection.execute(
                text("SELECT status, steps, flags, server_instance FROM episodes WHERE id = :id"),
                {"id": episode_id},
            ).one()

    def ended(self, episode_id: str, timeout_s: float = 10.0) -> Any:
        """The episode's row once its end is written (within a recorder batch of the end)."""
        deadline = time.monotonic() + timeout_s
        while (row := self.episode(episode_id)).status == "running":
            if time.monotonic() > deadline:
                pytest.fail(f"episode {episode_id} still running after {timeout_s:.0f} s")
            time.sleep(0.05)
        return row

    def step_indices(self, episode_id: str) -> list[int]:
        with self.engine.connect() as connection:
            return [
                row[0]
                for row in connection.execute(
                    text('SELECT "index" FROM steps WHERE episode_id = :id ORDER BY "index"'),
                    {"id": episode_id},
                )
            ]

    def events(self, episode_id: str) -> list[tuple[str, dict[str, Any]]]:
        with self.engine.connect() as connection:
            rows = connection.execute(
                text("SELECT kind, detail FROM episode_events WHERE episode_id = :id ORDER BY id"),
                {"id": episode_id},
            )
            return [(row.kind, row.detail) for row in rows]


def wait_until_serving(tier: Tier, processes: int, timeout_s: float = START_TIMEOUT_S) -> None:
    """Until every web process answers /healthz on its own port, and the proxy does."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if tier.process.poll() is not None:
            pytest.fail(f"humanlike run exited with {tier.process.returncode}:\n{tier.output()}")
        ports = [port for _, port in tier.web_processes().values()]
        if len(ports) == processes and all(healthy(f"http://127.0.0.1:{p}") for p in ports):
            if healthy(tier.base_url):
                return
        time.sleep(0.2)
    pytest.fail(f"not serving within {timeout_s:.0f} s:\n{tier.output()}")


def healthy(base_url: str) -> bool:
    try:
        return httpx.get(f"{base_url}/healthz", timeout=1.0).status_code == 200
    except httpx.TransportError:
        return False


def run_environment(tmp: Path, database_url: str, port: int) -> dict[str, str]:
    env = {
        key: value
        for key, value in os.environ.items()
        if not key.startswith("HUMANLIKE_") or key.startswith("HUMANLIKE_TEST_")
    }
    env.update(
        {
            "HUMANLIKE_DATA_DIR": str(tmp / "data"),
            "HUMANLIKE_DATABASE_URL": database_url,
            "HUMANLIKE_SECRET_KEY": TEST_SECRET_KEY,
            "HUMANLIKE_PORT": str(port),
            "HUMANLIKE_ADMIN_PASSWORD": "a-first-admin-password",
            "HUMANLIKE_PLAY_RESUME_TIMEOUT_S": "60",
        }
    )
    return env


@pytest.fixture(scope="module")
def tier(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Tier]:
    tmp = tmp_path_factory.mktemp("scaling")
    database_url = create_postgres_database()
    port = free_port()
    output_path = tmp / "run.log"
    with output_path.open("wb") as output:
        process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "run", "--no-worker", "--web-processes", "2"],
            cwd=PROJECT_ROOT,
            env=run_environment(tmp, database_url, port),
            stdout=output,
            stderr=subprocess.STDOUT,
        )
    engine = create_engine(database_url)
    running = Tier(f"http://127.0.0.1:{port}", process, output_path, engine)
    try:
        wait_until_serving(running, 2)
        yield running
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        engine.dispose()
        drop_postgres_database(database_url)


async def resume_with_retries(client: PlayClient, episode_id: str) -> dict[str, Any]:
    """`resume` as the browser does it: retried on `unknown_episode` a few times."""
    for _ in range(RESUME_RETRIES):
        answer = await client.resume(episode_id)
        if answer["type"] == "episode" or answer["code"] != "unknown_episode":
            return answer
        await asyncio.sleep(RESUME_RETRY_S)
    return answer


@dataclass
class Player:
    client: PlayClient
    token: str
    episode_id: str
    pid: int
    """The web process that holds the game."""


async def players_on_both_processes(tier: Tier) -> list[Player]:
    """Participants started through the proxy until each web process holds one game; one
    player per process (the others stop)."""
    held: dict[int, Player] = {}
    spare: list[PlayClient] = []
    for attempt in range(40):
        token = create_participant(tier.base_url)
        client = await PlayClient.connect(tier.base_url, "apple", token)
        episode = await client.start(seed=attempt)
        pid = tier.owner_pid(episode["episode"])
        if pid in held:
            spare.append(client)
        else:
            held[pid] = Player(client, token, episode["episode"], pid)
        if len(held) == 2:
            break
    for client in spare:
        await client.send({"type": "stop"})
        await client.close()
    assert len(held) == 2, "40 participants, and the proxy sent every one to the same process"
    return list(held.values())


def test_the_proxy_serves_pages_and_sockets_on_one_url_with_deflate_off(tier: Tier) -> None:
    page = httpx.get(f"{tier.base_url}/play/apple", timeout=10)
    assert page.status_code == 200 and "humanlike_route=" in page.headers["set-cookie"]
    token = create_participant(tier.base_url)
    url = tier.base_url.replace("http://", "ws://") + f"/ws/play/apple?token={token}"

    async def handshake() -> tuple[str | None, int]:
        async with connect(url, compression="deflate", open_timeout=20) as socket:
            extensions = socket.response.headers.get("Sec-WebSocket-Extensions")
            await socket.send('{"type":"start","seed":1}')
            frame_bytes = 0
            while not frame_bytes:
                message = await asyncio.wait_for(socket.recv(), 10)
                if isinstance(message, bytes):
                    frame_bytes = len(message)
            await socket.send('{"type":"stop"}')
            return extensions, frame_bytes

    extensions, frame_bytes = asyncio.run(handshake())
    assert extensions is None  # offered deflate, and no hop accepted it
    assert frame_bytes > 16


def test_a_forged_forwarded_for_does_not_escape_the_participant_throttle(tier: Tier) -> None:
    # nginx appends the address it saw to the client's X-Forwarded-For, and the web processes
    # believe only that last hop: a client naming a new address each time stays one address.
    # The client connects from 127.0.0.7 (a loopback address other than the proxy's own).
    limit = Settings.model_fields["participants_per_window"].default  # the tier's: not overridden
    transport = httpx.HTTPTransport(local_address="127.0.0.7")
    # Without cookies, as a script would send them: nginx then hashes every request by the
    # address it saw, so they all reach one web process.
    statuses = []
    with httpx.Client(transport=transport, base_url=tier.base_url, timeout=10) as client:
        for attempt in range(limit + 1):
            client.cookies.clear()
            forged = f"10.0.{attempt // 256}.{attempt % 256}"
            response = client.post(
                "/api/participants", json={"consent": True}, headers={"X-Forwarded-For": forged}
            )
            statuses.append(response.status_code)
    assert statuses == [201] * limit + [429]


def test_the_throttles_count_across_web_processes(tier: Tier) -> None:
    # Straight to each web process's own port in turn, as one client: the processes believe
    # 127.0.0.1's X-Forwarded-For (it is their proxy's address), so every request comes from
    # 203.0.113.20. Counted in the database, the two processes together allow each documented
    # limit once, not once each.
    ports = sorted(port for _, port in tier.web_processes().values())
    assert len(ports) == 2
    client_headers = {"X-Forwarded-For": "203.0.113.20"}
    limit = Settings.model_fields["participants_per_window"].default
    statuses = []
    with httpx.Client(headers=client_headers, timeout=20) as client:
        for attempt in range(2 * limit):
            response = client.post(
                f"http://127.0.0.1:{ports[attempt % 2]}/api/participants", json={"consent": True}
            )
            statuses.append(response.status_code)
        assert statuses == [201] * limit + [429] * limit
        assert response.json()["error"]["code"] == "rate_limited"
        assert 1 <= int(response.headers["retry-after"]) <= 60

        # Failed logins of one address and e-mail: the session cookie (one secret key) and its
        # CSRF token hold on both processes.
        attempts = Settings.model_fields["login_attempts_per_window"].default
        token = form_csrf_token(client.get(f"http://127.0.0.1:{ports[0]}/login").text)
        form = {"email": "admin@localhost", "password": "not-the-password", "csrf_token": token}
        logins = [
            client.post(
                f"http://127.0.0.1:{ports[attempt % 2]}/login", data=form, follow_redirects=False
            ).status_code
            for attempt in range(attempts + 2)
        ]
    assert logins == [400] * attempts + [429, 429]


def test_one_address_s_games_are_capped_across_web_processes(tier: Tier) -> None:
    # One address's participants start games on each web process in turn (their own ports, the
    # address in X-Forwarded-For as above): the two processes together run the address's
    # documented number of games, and the next start is refused server_busy.
    ports = sorted(port for _, port in tier.web_processes().values())
    address = {"X-Forwarded-For": "203.0.113.21"}
    cap = Settings.model_fields["play_games_per_address"].default
    tokens = [
        httpx.post(
            f"http://127.0.0.1:{ports[0]}/api/participants",
            json={"consent": True},
            headers=address,
            timeout=20,
        ).json()["token"]
        for _ in range(cap + 1)
    ]

    async def first_answer(socket: Any) -> dict[str, Any]:
        while True:
            message = await asyncio.wait_for(socket.recv(), 20)
            if isinstance(message, str):
                answer: dict[str, Any] = json.loads(message)
                if answer["type"] in ("episode", "error"):
                    return answer

    async def scenario() -> list[dict[str, Any]]:
        answers, sockets = [], []
        try:
            for number, token in enumerate(tokens):
                url = f"ws://127.0.0.1:{ports[number % 2]}/ws/play/apple?token={token}"
                socket = await connect(
                    url, additional_headers=address, compression=None, open_timeout=20
                )
                sockets.append(socket)
                await socket.send('{"type":"start","seed":1}')
                answers.append(await first_answer(socket))
        finally:
            for socket in sockets:
                await socket.send('{"type":"stop"}')
                await socket.close()
        return answers

    answers = asyncio.run(scenario())
    assert [answer["type"] for answer in answers] == ["episode"] * cap + ["error"]
    assert answers[-1]["code"] == "server_busy" and f"({cap})" in answers[-1]["message"]


def test_a_dropped_socket_resumes_in_memory_on_the_process_that_holds_the_game(
    tier: Tier,
) -> None:
    async def scenario() -> list[tuple[Player, dict[str, Any]]]:
        results = []
        for player in await players_on_both_processes(tier):
            await play_for(player.client, 0.5)
            await player.client.abort()
            again = await PlayClient.connect(tier.base_url, "apple", player.token)
            answer = await resume_with_retries(again, player.episode_id)
            await play_for(again, 0.3)
            await again.send({"type": "stop"})
            await again.next_message("end")
            await again.close()
            results.append((player, answer))
        return results

    for player, answer in asyncio.run(scenario()):
        assert answer["type"] == "episode", answer
        assert tier.owner_pid(player.episode_id) == player.pid  # the same process: no rebuild
        events = tier.events(player.episode_id)
        assert [kind for kind, _ in events][:4] == ["disconnect", "pause", "reconnect", "resume"]
        assert not any(detail.get("rebuilt") for _, detail in events)


def test_a_sigkilled_process_s_player_resumes_on_the_other_and_its_peer_plays_on(
    tier: Tier,
) -> None:
    async def scenario() -> dict[str, Any]:
        victim, peer = await players_on_both_processes(tier)
        await asyncio.gather(play_for(victim.client, 2.0), play_for(peer.client, 2.0))
        killed_at = time.monotonic()
        os.kill(victim.pid, signal.SIGKILL)
        await victim.client.wait_closed()
        again = await PlayClient.connect(tier.base_url, "apple", victim.token)
        answer = await resume_with_retries(again, victim.episode_id)
        await asyncio.gather(play_for(again, 1.0), play_for(peer.client, 1.0))
        await again.send({"type": "stop"})
        victim_end = await again.next_message("end")
        await again.close()
        peer_arrivals = [f.received_at for f in peer.client.frames if f.received_at > killed_at]
        # The peer's game waits, hidden (still `running`), while the killed process starts
        # again and sweeps at start-up.
        await peer.client.send({"type": "visibility", "hidden": True})
        await asyncio.to_thread(wait_until_serving, tier, 2)
        peer_status_after_restart = tier.episode(peer.episode_id).status
        await peer.client.send({"type": "visibility", "hidden": False})
        await play_for(peer.client, 0.3)
        await peer.client.send({"type": "stop"})
        peer_end = await peer.client.next_message("end")
        await peer.client.close()
        return {
            "victim": victim,
            "peer": peer,
            "answer": answer,
            "old_enough": max(
                f.step for f in victim.client.frames if f.received_at <= killed_at - 1.0
            ),
            "last_seen": victim.client.frames[-1],
            "first_after": again.frames[0],
            "victim_end": victim_end,
            "peer_arrivals": peer_arrivals,
            "peer_status_after_restart": peer_status_after_restart,
            "peer_end": peer_end,
        }

    outcome = asyncio.run(scenario())
    victim, peer, answer = outcome["victim"], outcome["peer"], outcome["answer"]
    assert answer["type"] == "episode", answer
    # Lost: at most the last batch (every step older than a second was kept); none twice.
    assert answer["step"] >= outcome["old_enough"] > 30
    assert outcome["first_after"].step == answer["step"]
    assert outcome["first_after"].seq > outcome["last_seen"].seq
    status, steps, flags, _ = tier.ended(victim.episode_id)
    assert (status, flags["ended_by"]) == ("abandoned", "stop")
    assert steps == outcome["victim_end"]["steps"]
    assert tier.step_indices(victim.episode_id) == list(range(steps))
    assert tier.owner_pid(victim.episode_id) == peer.pid
    reconnects = [detail for kind, detail in tier.events(victim.episode_id) if kind == "reconnect"]
    assert reconnects and reconnects[-1]["rebuilt"] is True

    # The peer played on: its frames kept coming (no gap of a second) ...
    arrivals = outcome["peer_arrivals"]
    assert len(arrivals) > 20
    assert max(later - earlier for earlier, later in itertools.pairwise(arrivals)) < 1.0
    # ... and the killed process, started again, left its running game alone.
    assert victim.pid not in {pid for pid, _ in tier.web_processes().values()}
    assert outcome["peer_status_after_restart"] == "running"
    status, steps, flags, _ = tier.ended(peer.episode_id)
    assert (status, flags["ended_by"]) == ("abandoned", "stop")
    assert steps == outcome["peer_end"]["steps"]
    assert tier.step_indices(peer.episode_id) == list(range(steps))


def test_two_processes_record_concurrent_games_with_no_step_lost_or_twice(tier: Tier) -> None:
    async def scenario() -> list[tuple[str, int]]:
        clients = [player.client for player in await players_on_both_processes(tier)]
        for _ in range(4):
            client = await PlayClient.connect(
                tier.base_url, "apple", create_participant(tier.base_url)
            )
            await client.start(seed=None)
            clients.append(client)
        await asyncio.gather(*(play_for(client, 2.0) for client in clients))
        ends = []
        for client in clients:
            await client.send({"type": "stop"})
            ends.append(await client.next_message("end"))
            await client.close()
        return [(end["episode"], end["steps"]) for end in ends]

    owners = set()
    for episode_id, steps in asyncio.run(scenario()):
        status, stored, _, owner = tier.ended(episode_id)
        owners.add(owner)
        assert status == "abandoned" and stored == steps > 30
        assert tier.step_indices(episode_id) == list(range(steps))
    assert len(owners) == 2


def run_refused(tmp_path: Path, database_url: str, extra: dict[str, str]) -> tuple[int, str]:
    env = {**run_environment(tmp_path, database_url, free_port()), **extra}
    finished = subprocess.run(
        [sys.executable, "-m", "app.cli", "run", "--no-worker", "--web-processes", "2"],
        cwd=PROJECT_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return finished.returncode, finished.stderr


def test_several_web_processes_on_sqlite_are_refused(tmp_path: Path) -> None:
    status, stderr = run_refused(tmp_path, f"sqlite:///{tmp_path / 'h.db'}", {})
    assert status == 1
    assert "2 web processes need PostgreSQL" in stderr and "SQLite" in stderr
    assert not (tmp_path / "h.db").exists()  # refused before anything started


def test_several_web_processes_without_nginx_are_refused(tmp_path: Path) -> None:
    database_url = "postgresql+psycopg://postgres@127.0.0.1:5432/unused"
    status, stderr = run_refused(
        tmp_path, database_url, {"HUMANLIKE_PROXY_BINARY": str(tmp_path / "no-nginx")}
    )
    assert status == 1
    assert "nginx" in stderr and "apt-get install nginx" in stderr
    assert str(tmp_path / "no-nginx") in stderr
