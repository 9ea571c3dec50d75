"""Fixtures every test file may use.

Databases (every database test runs on SQLite and on PostgreSQL):

- `db_url`: a fresh, empty database per test, parametrized `sqlite` / `postgresql`. The
  PostgreSQL one is a uniquely named database created on `HUMANLIKE_TEST_POSTGRES_URL` (default
  `postgresql+psycopg://postgres@127.0.0.1:5432/test`) and dropped afterwards. When PostgreSQL
  cannot be reached the test FAILS saying so; `HUMANLIKE_TEST_POSTGRES=skip` removes the
  `postgresql` parameter explicitly (and only then).
- `migrated_engine`: an engine on `db_url` after `alembic upgrade head` (a copy of a database
  migrated once per run; `tests/app/test_migrations.py` migrates fresh databases itself).
- `settings`: `Settings` with a temporary `data_dir` and the migrated `db_url`.
- `client`: a `fastapi.testclient.TestClient` on `create_app(settings)` (lifespan running).

Accounts:

- `admin_user`, `experimenter_user`: an `Account` (id, email, password, role) in the database.
- `login(client, account)`: logs the client in through the real form and sets its
  `X-CSRF-Token` header, so later state-changing requests pass CSRF.

Processes and browsers:

- `start_server(data_dir, port=None, env=None, database_url=None) -> LiveServer`: migrates the
  database (`database_url`, else a SQLite file under `data_dir`) and starts
  `python -m uvicorn app.web.main:create_app --factory` on a free loopback port (per-message
  deflate off and a 64 KiB message limit, like `humanlike run`); returns once
  `/healthz` answers.
  `LiveServer` has `base_url`, `process` (a `Popen`, e.g. to SIGKILL it), `data_dir`,
  `database_url`, `log_path`, `stop()` and `engine()` (a new engine on its database).
- `live_server`: one `start_server` per test on `db_url` (so on SQLite and on PostgreSQL, like
  every database test), stopped afterwards. Tests that start servers themselves pass
  `database_url=db_url`.
- `browser` (per module) / `page` (per test): Playwright's sync API driving Debian's
  `/usr/bin/chromium` headless; if it is missing the test fails saying how to install it.

Plain helpers, importable as `from tests.conftest import ...`: `start_server`, `LiveServer`,
`add_account(engine, email, role)`, `log_in`, `form_csrf_token(html)`, `free_port`,
`database_backends`, `create_postgres_database` / `drop_postgres_database`.

Password hashing inside the test process uses argon2id at minimal cost (`_cheap_password_hashing`).

Environment: pygame runs headless, and `HUMANLIKE_*` variables of the calling shell (other
than `HUMANLIKE_TEST_*`) are hidden from tests so they cannot change a test's settings.
"""

import asyncio
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from argon2 import PasswordHasher
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url

from app.db import make_engine, make_session_factory, migrate
from app.models import Role
from app.play.client import PlayClient
from app.play.protocol import WS_MAX_SIZE
from app.settings import Settings, get_settings, load_settings
from app.web import security
from app.web.security import create_user

# The job-kind tests' `configured` fixture.
pytest_plugins = ["tests.jobs_support"]

# pygame must never look for a screen or a sound card, in tests or in CI. (Nothing imported
# above loads pygame, so setting them here is early enough.)
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

PROJECT_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_TEST_POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
CHROMIUM_PATH = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
TEST_SECRET_KEY = "test-secret-key-not-for-production"
SERVER_START_TIMEOUT_S = 120.0
"""Long enough for a machine loaded by other work: importing the app alone has taken 29 s at a
load average of 28 on two cores."""


def postgres_admin_url() -> str:
    return os.environ.get("HUMANLIKE_TEST_POSTGRES_URL", DEFAULT_TEST_POSTGRES_URL)


def database_backends() -> list[str]:
    opt_out = os.environ.get("HUMANLIKE_TEST_POSTGRES", "").strip().lower()
    return ["sqlite"] if opt_out == "skip" else ["sqlite", "postgresql"]


@pytest.fixture(autouse=True, scope="session")
def _cheap_password_hashing() -> Iterator[None]:
    """argon2id with minimal cost inside the test process (the production cost is ~0.2 s of CPU
    per hash on these machines); subprocess servers keep the real cost."""
    with pytest.MonkeyPatch.context() as patch:
        cheap = PasswordHasher(time_cost=1, memory_cost=64, parallelism=1)
        patch.setattr(security, "password_hasher", cheap)
        yield


@pytest.fixture(autouse=True)
def _isolated_environment(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    for name in list(os.environ):
        if name.startswith("HUMANLIKE_") and not name.startswith("HUMANLIKE_TEST_"):
            monkeypatch.delenv(name)
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def create_postgres_database() -> str:
    """A new empty PostgreSQL database; its URL. Fails the test when the server is unreachable."""
    admin_url = postgres_admin_url()
    name = f"humanlike_test_{uuid.uuid4().hex[:12]}"
    admin_engine = create_engine(
        admin_url, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 5}
    )
    try:
        with admin_engine.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as error:
        pytest.fail(
            f"PostgreSQL is not reachable at {admin_url} ({type(error).__name__}: {error}). "
            "Start it (e.g. `pg_ctlcluster --skip-systemctl-redirect 15 main start`), point "
            "HUMANLIKE_TEST_POSTGRES_URL at a server, or opt out explicitly with "
            "HUMANLIKE_TEST_POSTGRES=skip.",
            pytrace=False,
        )
    finally:
        admin_engine.dispose()
    return make_url(admin_url).set(database=name).render_as_string(hide_password=False)


def drop_postgres_database(url: str) -> None:
    name = make_url(url).database
    admin_engine = create_engine(postgres_admin_url(), isolation_level="AUTOCOMMIT")
    try:
        with admin_engine.connect() as connection:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    finally:
        admin_engine.dispose()


@pytest.fixture(params=database_backends())
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'test.db'}"
        return
    url = create_postgres_database()
    try:
        yield url
    finally:
        drop_postgres_database(url)


@pytest.fixture(scope="session")
def _migrated_templates(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """One migrated database per backend, made once per run; tests get copies of it."""
    templates: dict[str, str] = {}
    yield templates
    if "postgresql" in templates:
        drop_postgres_database(templates["postgresql"])


def _migrated_template(backend: str, templates: dict[str, str], tmp_dir: Path) -> str:
    if backend not in templates:
        url = (
            f"sqlite:///{tmp_dir / 'template.db'}"
            if backend == "sqlite"
            else create_postgres_database()
        )
        migrate(url)
        templates[backend] = url
    return templates[backend]


@pytest.fixture
def migrated_engine(
    db_url: str,
    _migrated_templates: dict[str, str],
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[Engine]:
    """`db_url` at `alembic upgrade head`: a copy of a database migrated once per test run
    (same schema and alembic_version as running the migrations here, in a fraction of the time;
    tests/app/test_migrations.py runs the migrations themselves on fresh databases)."""
    backend = make_url(db_url).get_backend_name()
    template = _migrated_template(backend, _migrated_templates, tmp_path_factory.getbasetemp())
    if backend == "sqlite":
        shutil.copyfile(str(make_url(template).database), str(make_url(db_url).database))
    else:
        name, template_name = make_url(db_url).database, make_url(template).database
        admin_engine = create_engine(postgres_admin_url(), isolation_level="AUTOCOMMIT")
        try:
            with admin_engine.connect() as connection:
                connection.execute(text(f'DROP DATABASE "{name}"'))
                connection.execute(text(f'CREATE DATABASE "{name}" TEMPLATE "{template_name}"'))
        finally:
            admin_engine.dispose()
    engine = make_engine(db_url)
    yield engine
    engine.dispose()


@pytest.fixture
def settings(migrated_engine: Engine, db_url: str, tmp_path: Path) -> Settings:
    return load_settings(
        data_dir=tmp_path / "data", database_url=db_url, secret_key=TEST_SECRET_KEY
    )


@pytest.fixture
def client(settings: Settings) -> Iterator[Any]:
    from fastapi.testclient import TestClient

    from app.web.main import create_app

    with TestClient(create_app(settings)) as test_client:
        yield test_client


@dataclass(frozen=True)
class Account:
    id: int
    email: str
    password: str
    role: Role


def add_account(engine: Engine, email: str, role: Role, password: str | None = None) -> Account:
    password = password or f"pw-{uuid.uuid4().hex[:12]}"
    with make_session_factory(engine)() as session:
        user = create_user(session, email, password, role)
        session.commit()
        return Account(id=user.id, email=user.email, password=password, role=role)


@pytest.fixture
def admin_user(migrated_engine: Engine) -> Account:
    return add_account(migrated_engine, "admin@example.org", Role.ADMIN)


@pytest.fixture
def experimenter_user(migrated_engine: Engine) -> Account:
    return add_account(migrated_engine, "experimenter@example.org", Role.EXPERIMENTER)


CSRF_FIELD_PATTERN = re.compile(r'name="csrf_token" value="([^"]+)"')


def form_csrf_token(html: str) -> str:
    match = CSRF_FIELD_PATTERN.search(html)
    assert match, "the page has no csrf_token field"
    return match.group(1)


def log_in(client: Any, account: Account) -> None:
    """Log `client` in through the login form; set its X-CSRF-Token header for later requests."""
    token = form_csrf_token(client.get("/login").text)
    response = client.post(
        "/login",
        data={"email": account.email, "password": account.password, "csrf_token": token},
        follow_redirects=False,
    )
    assert response.status_code == 303, f"login failed: {response.status_code} {response.text}"
    me = client.get("/api/me")
    assert me.status_code == 200, me.text
    client.headers["X-CSRF-Token"] = me.json()["csrf_token"]


@pytest.fixture
def login() -> Callable[[Any, Account], None]:
    return log_in


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class LiveServer:
    base_url: str
    process: subprocess.Popen[bytes]
    data_dir: Path
    log_path: Path
    database_url: str

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def engine(self) -> Engine:
        """A new engine on the server's database (the caller disposes of it)."""
        return create_engine(self.database_url)

    def settings(self) -> Settings:
        """The server's settings, as a process beside it (same data directory) reads them."""
        return load_settings(
            data_dir=self.data_dir, database_url=self.database_url, secret_key=TEST_SECRET_KEY
        )


def start_server(
    data_dir: Path,
    port: int | None = None,
    env: dict[str, str] | None = None,
    database_url: str | None = None,
) -> LiveServer:
    """A real uvicorn process serving the app on a migrated database: `database_url`, else a
    SQLite file under `data_dir`."""
    data_dir.mkdir(parents=True, exist_ok=True)
    port = port or free_port()
    server_env = {
        key: value
        for key, value in os.environ.items()
        if not key.startswith("HUMANLIKE_") or key.startswith("HUMANLIKE_TEST_")
    }
    server_env.update(
        {
            "HUMANLIKE_DATA_DIR": str(data_dir),
            "HUMANLIKE_DATABASE_URL": database_url or f"sqlite:///{data_dir / 'humanlike.db'}",
            "HUMANLIKE_SECRET_KEY": TEST_SECRET_KEY,
            "HUMANLIKE_HOST": "127.0.0.1",
            "HUMANLIKE_PORT": str(port),
        }
    )
    server_env.update(env or {})
    migrate(server_env["HUMANLIKE_DATABASE_URL"])
    log_path = data_dir / f"server-{port}.log"
    command = [
        sys.executable, "-m", "uvicorn", "app.web.main:create_app", "--factory",
        "--host", "127.0.0.1", "--port", str(port), "--ws-per-message-deflate", "false",
        "--ws-max-size", str(WS_MAX_SIZE),
    ]  # fmt: skip
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            command, cwd=PROJECT_ROOT, env=server_env, stdout=log_file, stderr=subprocess.STDOUT
        )
    server = LiveServer(
        f"http://127.0.0.1:{port}",
        process,
        data_dir,
        log_path,
        server_env["HUMANLIKE_DATABASE_URL"],
    )
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            pytest.fail(f"the server exited with {process.returncode}:\n{server.log()}")
        try:
            if httpx.get(f"{server.base_url}/healthz", timeout=1.0).status_code == 200:
                return server
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    server.stop()
    pytest.fail(f"no answer from /healthz within {SERVER_START_TIMEOUT_S} s:\n{server.log()}")


@pytest.fixture
def live_server(tmp_path: Path, db_url: str) -> Iterator[LiveServer]:
    server = start_server(tmp_path / "live-data", database_url=db_url)
    yield server
    server.stop()


# Module scope, not session: Playwright's sync API keeps an event loop running in the main thread
# while it is open, and `asyncio.run` in any later test would fail.
@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not Path(CHROMIUM_PATH).exists():
        pytest.fail(
            f"{CHROMIUM_PATH} is missing: browser tests need Debian's chromium "
            "(`apt-get install -y chromium`; `make test` installs it when run as root).",
            pytrace=False,
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM_PATH, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    context = browser.new_context()
    new_page = context.new_page()
    yield new_page
    context.close()


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread for the module, restored after: on two shared cores, more torch
    threads than free cores make training many times slower. Module-scoped, so that a module's
    own module-scoped fixtures that train can ask for it and train on one thread too (pytest sets
    up wider-scoped fixtures first, so a function-scoped one would come after them)."""
    import torch  # here, so that tests which never train do not pay for importing torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


async def play_for(client: PlayClient, seconds: float) -> None:
    """Play Apple for `seconds`: a turn of keys every 0.1 s."""
    keys = [["ArrowRight"], ["ArrowDown"], ["ArrowLeft"], []]
    deadline = time.monotonic() + seconds
    turn = 0
    while time.monotonic() < deadline:
        await client.send_input(keys[turn % len(keys)])
        turn += 1
        await asyncio.sleep(0.1)
