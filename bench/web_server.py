"""The web service as `humanlike run` starts it, in a child process, for the load benchmarks:
its environment, its start once `/healthz` answers, its stop."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from bench.paths import PROJECT_ROOT


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def answers_healthz(base_url: str, within_s: float) -> bool:
    """Whether `base_url/healthz` answers 200 within `within_s` seconds (asked at once, then
    every 0.2 s, a refused connection counting as not yet; `within_s` 0 asks once)."""
    deadline = time.monotonic() + within_s
    while True:
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(f"{base_url}/healthz", timeout=1).status_code == 200:
                return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.2)


def service_environment(
    data_dir: Path, database_url: str, extra_env: dict[str, str] | None = None
) -> dict[str, str]:
    """This process's environment without its `HUMANLIKE_*` settings, with the service's data
    folder, database, a bench secret key, no display or audio, and `extra_env`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("HUMANLIKE_")}
    env.update(
        HUMANLIKE_DATA_DIR=str(data_dir),
        HUMANLIKE_DATABASE_URL=database_url,
        HUMANLIKE_SECRET_KEY="bench",
        SDL_VIDEODRIVER="dummy",
        SDL_AUDIODRIVER="dummy",
        **(extra_env or {}),
    )
    return env


def start_when_healthy(
    command: list[str], env: dict[str, str], log: Path, base_url: str, within_s: float = 60
) -> subprocess.Popen[bytes]:
    """`command` started from the project root with its output in `log`, once `base_url`
    answers `/healthz`; killed, and a `RuntimeError` quoting its log, if it does not in time."""
    with log.open("wb") as output:
        process = subprocess.Popen(
            command, cwd=PROJECT_ROOT, env=env, stdout=output, stderr=subprocess.STDOUT
        )
    if answers_healthz(base_url, within_s):
        return process
    process.kill()
    process.wait()
    tail = log.read_text(errors="replace")[-2000:]
    raise RuntimeError(f"`{' '.join(command)}` did not answer within {within_s:.0f} s: {tail}")


def start_web_server(
    data_dir: Path, database_url: str, extra_env: dict[str, str] | None = None
) -> tuple[subprocess.Popen[bytes], str]:
    """`python -m app.web.server` on a free port over a migrated database, with only the given
    `HUMANLIKE_*` settings (the caller's are dropped); its process and base URL once
    `/healthz` answers (its log in `data_dir/server.log`)."""
    port = free_port()
    env = service_environment(
        data_dir, database_url, {"HUMANLIKE_PORT": str(port), **(extra_env or {})}
    )
    base_url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "app.web.server"]
    return start_when_healthy(command, env, data_dir / "server.log", base_url), base_url


def stop(
    process: subprocess.Popen[bytes], within_s: float, signal_number: int = signal.SIGTERM
) -> None:
    """Ask `process` to stop (`signal_number`, SIGTERM by default) and kill it if it has not
    within `within_s` seconds."""
    process.send_signal(signal_number)
    try:
        process.wait(timeout=within_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
