"""`GET /healthz` reports the database, including while it is unreachable and after it returns.

The outage is real: the app talks to PostgreSQL through a TCP proxy that the test stops (every
connection cut, the port closed) and starts again on the same port. (An open SQLite file cannot
become unreachable, so the outage is a PostgreSQL test.)
"""

import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url

from app.db import make_engine, make_session_factory, migrate
from app.models import Episode, EpisodeSource, EpisodeStatus
from app.settings import load_settings
from app.web.main import create_app
from tests.conftest import (
    LiveServer,
    create_postgres_database,
    database_backends,
    drop_postgres_database,
    free_port,
)


class TcpProxy:
    """Forwards a loopback port to `target`; `stop()` cuts every connection and closes the port."""

    def __init__(self, target: tuple[str, int], port: int) -> None:
        self.target = target
        self.port = port
        self._sockets: list[socket.socket] = []
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None

    def start(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen()
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def stop(self) -> None:
        with self._lock:
            sockets, self._sockets = self._sockets, []
        if self._listener is not None:
            sockets.append(self._listener)
            self._listener = None
        for sock in sockets:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            with self._lock:
                self._sockets += [client, upstream]
            for source, sink in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(source, sink), daemon=True).start()

    @staticmethod
    def _pump(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for sock in (source, sink):
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass


@pytest.fixture(
    params=[
        pytest.param(
            "postgresql",
            marks=[]
            if "postgresql" in database_backends()
            else [pytest.mark.skip(reason="PostgreSQL opted out: HUMANLIKE_TEST_POSTGRES=skip")],
        )
    ]
)
def proxied_postgres(request: pytest.FixtureRequest) -> Iterator[tuple[str, TcpProxy]]:
    """A migrated PostgreSQL database reached through a running `TcpProxy`: (URL, proxy)."""
    real_url = create_postgres_database()
    migrate(real_url)
    parsed = make_url(real_url)
    proxy = TcpProxy((parsed.host or "127.0.0.1", parsed.port or 5432), free_port())
    proxy.start()
    try:
        yield parsed.set(host="127.0.0.1", port=proxy.port).render_as_string(False), proxy
    finally:
        proxy.stop()
        drop_postgres_database(real_url)


def test_healthz_ok(client: TestClient) -> None:
    response = client.get("/healthz")
    assert response.status_code == 200
    assert response.json() == {"status": "ok", "db": "ok"}


def test_healthz_reports_a_database_outage_and_recovers_by_itself(
    proxied_postgres: tuple[str, TcpProxy], tmp_path: Path
) -> None:
    url, proxy = proxied_postgres
    settings = load_settings(data_dir=tmp_path / "data", database_url=url, secret_key="k")
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").json() == {"status": "ok", "db": "ok"}

        proxy.stop()
        down = client.get("/healthz")
        assert (down.status_code, down.json()) == (503, {"status": "unavailable", "db": "down"})
        # Routes that need the database answer 503 in the error format meanwhile.
        gone = client.post("/api/participants", json={"consent": True})
        assert (gone.status_code, gone.json()["error"]["code"]) == (503, "database_unavailable")

        proxy.start()
        up = client.get("/healthz")
        assert (up.status_code, up.json()) == (200, {"status": "ok", "db": "ok"})


def test_healthz_is_public_on_a_real_server(live_server: LiveServer) -> None:
    response = httpx.get(f"{live_server.base_url}/healthz")
    assert response.status_code == 200
    assert response.json() == {"status": "ok", "db": "ok"}


def test_the_service_starts_while_the_database_is_down_and_catches_up_when_it_returns(
    proxied_postgres: tuple[str, TcpProxy], tmp_path: Path
) -> None:
    url, proxy = proxied_postgres
    engine = make_engine(url)
    with make_session_factory(engine)() as session, session.begin():
        session.add(
            Episode(
                id="orphan",
                game="apple",
                game_version="1",
                source=EpisodeSource.BOT,
                status=EpisodeStatus.RUNNING,
                server_instance="a-dead-process",
            )
        )
    proxy.stop()
    # The test's own connection died with the proxy a moment ago, too soon for the pool's idle
    # ping (app.db.IDLE_PING_S): it reads the result afresh.
    engine.dispose()
    settings = load_settings(data_dir=tmp_path / "data", database_url=url, secret_key="k")
    with TestClient(create_app(settings)) as client:
        down = client.get("/healthz")
        assert (down.status_code, down.json()) == (503, {"status": "unavailable", "db": "down"})

        proxy.start()
        up = client.get("/healthz")
        assert (up.status_code, up.json()) == (200, {"status": "ok", "db": "ok"})
        # The start-up sweep of orphaned episodes, deferred by the outage, runs by itself.
        assert client.app.state.play_hub.sink.wait_idle(timeout=20)
        with make_session_factory(engine)() as session:
            orphan = session.get(Episode, "orphan")
            assert orphan is not None
            assert orphan.status == EpisodeStatus.INTERRUPTED
            assert orphan.flags["ended_by"] == "server_died"
    engine.dispose()
