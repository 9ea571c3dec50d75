"""A worker process beside a live server, for the browser tests that need jobs run:
`running_worker(server)`."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from tests.conftest import PROJECT_ROOT, TEST_SECRET_KEY, LiveServer


@contextmanager
def running_worker(server: LiveServer) -> Iterator[subprocess.Popen[bytes]]:
    """A `humanlike worker` process on `server`'s database and data folder (polling and beating
    every 0.2 s, torch on one thread), its output in `worker.log` there; stopped (SIGTERM, then
    SIGKILL after 15 s) on leaving."""
    env = {
        key: value
        for key, value in os.environ.items()
        if not key.startswith("HUMANLIKE_") or key.startswith("HUMANLIKE_TEST_")
    }
    env.update(
        {
            "HUMANLIKE_DATA_DIR": str(server.data_dir),
            "HUMANLIKE_DATABASE_URL": server.database_url,
            "HUMANLIKE_SECRET_KEY": TEST_SECRET_KEY,
            "HUMANLIKE_WORKER_HEARTBEAT_S": "0.2",
            "HUMANLIKE_WORKER_POLL_S": "0.2",
            "HUMANLIKE_TORCH_THREADS": "1",
        }
    )
    with (server.data_dir / "worker.log").open("wb") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "worker"],
            cwd=PROJECT_ROOT,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            yield process
        finally:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
