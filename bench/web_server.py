"""The web service as `humanlike run` starts it, in a child process, for the load benchmarks."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

PROJECT_ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def answers_healthz(base_url: str, within_s: float) -> bool:
    """Whether `base_url/healthz` answers 200 within `within_s` seconds (asked every 0.2 s, a
    refused connection counting as not yet)."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(f"{base_url}/healthz", timeout=1).status_code == 200:
                return True
        time.sleep(0.2)
    return False


def start_web_server(
    data_dir: Path, database_url: str, extra_env: dict[str, str] | None = None
) -> tuple[subprocess.Popen[bytes], str]:
    """`python -m app.web.server` on a free port over a migrated database, with only the given
    `HUMANLIKE_*` settings (the caller's are dropped); its process and base URL once
    `/healthz` answers (its log in `data_dir/server.log`)."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("HUMANLIKE_")}
    env.update(
        HUMANLIKE_DATA_DIR=str(data_dir),
        HUMANLIKE_DATABASE_URL=database_url,
        HUMANLIKE_SECRET_KEY="bench",
        HUMANLIKE_PORT=str(port),
        **(extra_env or {}),
    )
    log = (data_dir / "server.log").open("wb")
    process = subprocess.Popen(
        [sys.executable, "-m", "app.web.server"],
        cwd=PROJECT_ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base_url = f"http://127.0.0.1:{port}"
    if answers_healthz(base_url, 60):
        return process, base_url
    process.kill()
    raise SystemExit("the server did not start")
