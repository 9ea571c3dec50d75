"""The abuse the served processes hold, with real processes and real signals: X-Forwarded-For
believed only from configured proxies, half-sent requests closed, the worker of `humanlike run`
SIGKILLed (restarted, its job requeued or failed, the web service serving throughout), and
`humanlike run` itself SIGKILLed (its children stop too)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import psutil
import pytest
from sqlalchemy import select

from app.db import open_database
from app.jobs.queue import enqueue
from app.models import Job, JobStatus
from app.tasks import KINDS
from tests.conftest import PROJECT_ROOT, TEST_SECRET_KEY, free_port


@dataclass
class Running:
    process: subprocess.Popen[bytes]
    base_url: str
    database_url: str
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def _humanlike(tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> Running:
    data_dir = tmp_path / "data"
    port = free_port()
    database_url = f"sqlite:///{data_dir / 'humanlike.db'}"
    server_env = {
        key: value
        for key, value in os.environ.items()
        if not key.startswith("HUMANLIKE_") or key.startswith("HUMANLIKE_TEST_")
    }
    server_env.update(
        HUMANLIKE_DATA_DIR=str(data_dir),
        HUMANLIKE_DATABASE_URL=database_url,
        HUMANLIKE_SECRET_KEY=TEST_SECRET_KEY,
        HUMANLIKE_ADMIN_PASSWORD="admin-password-1",
        HUMANLIKE_PORT=str(port),
        HUMANLIKE_WORKER_POLL_S="0.2",
        HUMANLIKE_WORKER_HEARTBEAT_S="0.5",
        **(env or {}),
    )
    tmp_path.mkdir(parents=True, exist_ok=True)
    log_path = tmp_path / f"humanlike-{port}.log"
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", *args],
            cwd=PROJECT_ROOT,
            env=server_env,
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    running = Running(process, f"http://127.0.0.1:{port}", database_url, log_path)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if process.poll() is not None:
            pytest.fail(f"humanlike {args} exited {process.returncode}:\n{running.log()}")
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(f"{running.base_url}/healthz", timeout=1).status_code == 200:
                return running
        time.sleep(0.2)
    pytest.fail(f"humanlike {args} did not answer:\n{running.log()}")


def _stop(running: Running) -> None:
    tree = []
    with contextlib.suppress(psutil.NoSuchProcess):
        tree = psutil.Process(running.process.pid).children(recursive=True)
    if running.process.poll() is None:
        running.process.send_signal(signal.SIGTERM)
        try:
            running.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            running.process.kill()
            running.process.wait()
    for child in tree:
        with contextlib.suppress(psutil.NoSuchProcess):
            child.kill()


@pytest.fixture
def stoppable() -> Iterator[list[Running]]:
    started: list[Running] = []
    yield started
    for running in started:
        _stop(running)


# -- 16: X-Forwarded-For -------------------------------------------------------------------------


def _participants_with_forged_addresses(running: Running) -> list[int]:
    return [
        httpx.post(
            f"{running.base_url}/api/participants",
            json={"consent": True},
            headers={"X-Forwarded-For": f"203.0.113.{number}"},
        ).status_code
        for number in range(1, 4)
    ]


def test_x_forwarded_for_is_not_believed_unless_the_proxy_is_configured(
    tmp_path: Path, stoppable: list[Running]
) -> None:
    limit = {"HUMANLIKE_PARTICIPANTS_PER_WINDOW": "2"}
    plain = _humanlike(tmp_path / "plain", "serve", env=limit)
    stoppable.append(plain)
    assert _participants_with_forged_addresses(plain) == [201, 201, 429]
    _stop(plain)
    assert "203.0.113." not in plain.log()  # the access log names the real peer
    assert "127.0.0.1:" in plain.log()

    trusted = _humanlike(
        tmp_path / "trusted", "serve", env={**limit, "HUMANLIKE_TRUSTED_PROXIES": "127.0.0.1"}
    )
    stoppable.append(trusted)
    assert _participants_with_forged_addresses(trusted) == [201, 201, 201]
    _stop(trusted)
    assert "203.0.113.3:" in trusted.log()


# -- 12: slow clients ----------------------------------------------------------------------------


def _closed_by_server(sock: socket.socket) -> bool:
    """The server closed it without answering it (EOF, or a reset)."""
    sock.settimeout(0.05)
    try:
        return sock.recv(4096) == b""
    except TimeoutError:
        return False
    except OSError:
        return True


def test_half_sent_requests_are_closed_after_the_header_timeout(
    tmp_path: Path, stoppable: list[Running]
) -> None:
    running = _humanlike(tmp_path, "serve", env={"HUMANLIKE_HEADER_TIMEOUT_S": "1"})
    stoppable.append(running)
    port = int(running.base_url.rsplit(":", 1)[1])
    half_sent = []
    for _ in range(100):
        sock = socket.create_connection(("127.0.0.1", port))
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        half_sent.append(sock)
    silent = socket.create_connection(("127.0.0.1", port))  # connects, sends nothing
    dribbler = socket.create_connection(("127.0.0.1", port))
    dribbler.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
    try:
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline:  # a byte every 0.2 s does not keep it open
            with contextlib.suppress(OSError):
                dribbler.sendall(b"a")
            time.sleep(0.2)
        # Meanwhile the server answers everyone else.
        assert httpx.get(f"{running.base_url}/healthz", timeout=2).status_code == 200
        still_open = [s for s in [*half_sent, silent, dribbler] if not _closed_by_server(s)]
        assert not still_open, f"{len(still_open)} of 102 slow connections still open"
    finally:
        for sock in [*half_sent, silent, dribbler]:
            sock.close()
    # A normal keep-alive client is not affected.
    with httpx.Client(base_url=running.base_url) as client:
        for _ in range(3):
            assert client.get("/healthz").status_code == 200
            time.sleep(0.5)


# -- 13 and 23: the processes of `humanlike run` -----------------------------------------------


def _children(running: Running) -> dict[str, psutil.Process]:
    found = {}
    for child in psutil.Process(running.process.pid).children():
        command = " ".join(child.cmdline())
        found["worker" if " worker" in command else "web"] = child
    return found


def _wait_for(predicate: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(0.1)
    return bool(predicate())  # type: ignore[operator]


def _job(running: Running, job_id: int) -> Job:
    with open_database(running.database_url) as sessions, sessions() as session:
        return session.get_one(Job, job_id)


def test_a_sigkilled_worker_is_restarted_its_job_requeued_and_the_web_goes_on(
    tmp_path: Path, stoppable: list[Running]
) -> None:
    running = _humanlike(tmp_path, "run")
    stoppable.append(running)
    assert _wait_for(lambda: "worker" in _children(running), 20)
    with open_database(running.database_url) as sessions, sessions() as session:
        retried = enqueue(session, KINDS["sleep"], {"seconds": 3}).id
        doomed = enqueue(session, KINDS["sleep"], {"seconds": 30}, max_attempts=1).id
        session.commit()
    assert _wait_for(lambda: _job(running, retried).status == JobStatus.RUNNING, 20)
    first_worker = _children(running)["worker"]
    first_worker.send_signal(signal.SIGKILL)
    # The web service serves throughout; a new worker takes the job again and finishes it.
    for _ in range(10):
        assert httpx.get(f"{running.base_url}/healthz", timeout=2).status_code == 200
        time.sleep(0.1)
    assert running.process.poll() is None, running.log()
    assert _wait_for(lambda: _job(running, retried).status == JobStatus.SUCCEEDED, 30), (
        running.log()
    )
    job = _job(running, retried)
    assert job.attempts == 2
    second_worker = _children(running)["worker"]
    assert second_worker.pid != first_worker.pid
    # A job that takes its worker down on its last attempt ends failed, well before the
    # 60 s stale timeout.
    assert _wait_for(lambda: _job(running, doomed).status == JobStatus.RUNNING, 20)
    second_worker.send_signal(signal.SIGKILL)
    assert _wait_for(lambda: _job(running, doomed).status == JobStatus.FAILED, 10)
    assert "died" in (_job(running, doomed).error or "")
    assert httpx.get(f"{running.base_url}/healthz", timeout=2).status_code == 200
    assert "worker exited with status -9" in running.log()
    with open_database(running.database_url) as sessions, sessions() as session:
        assert session.scalars(select(Job.status).order_by(Job.id)).all() == [
            JobStatus.SUCCEEDED,
            JobStatus.FAILED,
        ]


def test_a_sigkilled_run_takes_its_web_and_worker_children_with_it(
    tmp_path: Path, stoppable: list[Running]
) -> None:
    running = _humanlike(tmp_path, "run")
    stoppable.append(running)
    assert _wait_for(lambda: len(_children(running)) == 2, 20)
    children = list(_children(running).values())
    running.process.send_signal(signal.SIGKILL)
    running.process.wait()

    def all_gone() -> bool:
        return not any(
            child.is_running() and child.status() != psutil.STATUS_ZOMBIE for child in children
        )

    try:
        assert _wait_for(all_gone, 20), [c.pid for c in children if c.is_running()]
        with pytest.raises(httpx.TransportError):
            httpx.get(f"{running.base_url}/healthz", timeout=1)
    finally:
        for child in children:  # orphans, if it failed
            with contextlib.suppress(psutil.NoSuchProcess):
                child.kill()


def test_the_served_configuration() -> None:
    from app.settings import load_settings
    from app.web.server import HeaderTimeoutProtocol, uvicorn_config

    config = uvicorn_config(load_settings(header_timeout_s=7, keep_alive_timeout_s=45, port=8123))
    assert config.proxy_headers is False
    assert config.timeout_keep_alive == 45
    assert config.ws_per_message_deflate is False and config.ws_max_size == 64 * 1024
    assert isinstance(config.http, type) and issubclass(config.http, HeaderTimeoutProtocol)
    assert config.http.header_timeout_s == 7 and config.port == 8123
