"""Database engine and sessions (SQLAlchemy 2.0, synchronous).

`make_engine(url)` builds the one engine a process uses; `make_session_factory(engine)` the
sessions; `open_database(url)` both, for a `with` block that disposes of the engine after. The
web service is async but talks to the database through plain sync sessions: FastAPI runs sync
dependencies and routes in its thread pool, and async code that needs the database calls
`anyio.to_thread.run_sync` / `asyncio.to_thread`.

SQLite gets write-ahead logging (readers never block the one writer), `foreign_keys=ON` (off by
default in SQLite) and a busy timeout, so the web service and the worker can share the file; a
new SQLite file is created readable by its owner only (0600), as the secret key is. Within one
process, `one_writer(session)` has SQLite writers take turns on a lock (the participants'
answers and joins use it). The pool keeps a connection for each request thread (`POOL_SIZE`);
PostgreSQL connections are pinged before use only after they sat idle (`IDLE_PING_S`), and
recycled after `POOL_RECYCLE_S`.
"""

from __future__ import annotations

import functools
import hashlib
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

from alembic import command
from alembic.config import Config
from sqlalchemy import Dialect, Engine, Result, create_engine, event, func, select, text
from sqlalchemy.engine import URL, CursorResult, make_url
from sqlalchemy.engine.default import DefaultDialect
from sqlalchemy.exc import DisconnectionError
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import ConnectionPoolEntry, PoolProxiedConnection, QueuePool

PROJECT_ROOT = Path(__file__).resolve().parent.parent
SQLITE_BUSY_TIMEOUT_MS = 10_000
CONNECT_TIMEOUT_S = 3
POOL_SIZE = 40
"""Connections the pool keeps: one for each of the web process's request threads (Starlette runs
sync routes on anyio's thread pool, 40 threads by default). With fewer, requests queue twice,
for a thread and then for a connection, and the pool's overflow connections are closed on
return and opened again under load. Opened on demand: an idle process holds only what it used."""
POOL_OVERFLOW = 10
"""Beyond `POOL_SIZE`, for the threads outside the request pool (the recorder, its heartbeat)."""
IDLE_PING_S = 0.5
"""A PostgreSQL connection idle this long is pinged before use (`_ping_if_idle`); one in steady
use is not: a ping on every checkout (`pool_pre_ping`) was a round trip of every request, the
answer's included (docs/benchmarks.md, "Study")."""
POOL_RECYCLE_S = 1800
"""PostgreSQL connections older than this are replaced at checkout (server-side and firewall
idle timeouts, memory a long-lived backend holds)."""


def make_engine(url: str, **kwargs: Any) -> Engine:
    """An engine for `url`; SQLite files get WAL, foreign keys and a busy timeout."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:" and not parsed.query.get("uri"):
            _create_private_file(Path(parsed.database))
        connect_args = {"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}
        engine = create_engine(url, connect_args=connect_args, **_pool_settings(parsed, kwargs))
        event.listen(engine, "connect", _configure_sqlite_connection)
        return engine
    # The connect timeout keeps /healthz answering quickly while the server is unreachable.
    pool = _pool_settings(parsed, kwargs)
    if "poolclass" not in kwargs:
        # The most recently used connection first: the busy ones stay busy (and unpinged),
        # the rest idle and are pinged when a burst needs them.
        pool = {"pool_recycle": POOL_RECYCLE_S, "pool_use_lifo": True, **pool}
    engine = create_engine(url, connect_args={"connect_timeout": CONNECT_TIMEOUT_S}, **pool)
    event.listen(engine, "checkin", _note_checkin)
    event.listen(engine, "checkout", functools.partial(_ping_if_idle, engine.dialect))
    return engine


def _note_checkin(_dbapi_connection: Any, record: ConnectionPoolEntry) -> None:
    record.info["idle_since"] = time.monotonic()


def _ping_if_idle(
    dialect: Dialect,
    dbapi_connection: Any,
    record: ConnectionPoolEntry,
    _proxy: PoolProxiedConnection,
) -> None:
    """Ping (the dialect's own ping) a pooled connection that sat idle for `IDLE_PING_S` before
    handing it out; a dead one raises `DisconnectionError`, on which the pool discards it and
    checks out a fresh one, so a server restart or a network cut costs no request that starts
    after it. A connection that dies while in use fails its request (503
    `database_unavailable`, nothing half-written: the transaction never committed), and the
    pool replaces every connection opened before that failure."""
    idle_since = record.info.get("idle_since")
    if idle_since is None or time.monotonic() - idle_since < IDLE_PING_S:
        return
    try:
        alive = dialect.do_ping(dbapi_connection)
    except Exception as error:
        raise DisconnectionError(f"a pooled connection is dead: {error}") from error
    if not alive:
        raise DisconnectionError("a pooled connection is dead")


def _pool_settings(parsed: URL, kwargs: dict[str, Any]) -> dict[str, Any]:
    """`kwargs` with the pool's size (`POOL_SIZE`, `POOL_OVERFLOW`) where the dialect pools
    connections in a `QueuePool` (PostgreSQL, SQLite files) and the caller chose no pool;
    in-memory SQLite keeps its single-connection pool."""
    dialect = cast(type[DefaultDialect], parsed.get_dialect())
    if "poolclass" in kwargs or not issubclass(dialect.get_pool_class(parsed), QueuePool):
        return kwargs
    return {"pool_size": POOL_SIZE, "max_overflow": POOL_OVERFLOW, **kwargs}


def _create_private_file(path: Path) -> None:
    """Create the SQLite file (and its folder) readable by its owner only, as the secret key is:
    it holds participants' recruiting ids. SQLite gives its -wal and -shm files the same mode.
    An existing file keeps its mode."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        descriptor = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except FileExistsError:
        return
    os.close(descriptor)


def _configure_sqlite_connection(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    cursor.close()


_SQLITE_WRITERS: dict[str, threading.Lock] = {}
_SQLITE_WRITERS_GUARD = threading.Lock()


@contextmanager
def one_writer(session: Session) -> Iterator[None]:
    """Hold the block's writes to one writer at a time in this process, when `session` writes to
    a SQLite file; nothing otherwise (PostgreSQL locks rows, not the database).

    SQLite lets one connection write at a time; the others wait in its busy handler, which
    sleeps and polls (1, 2, 5 … 100 ms), so under many concurrent writers a waiter can miss
    its turn again and again, and past the busy timeout its request fails. Threads waiting on
    a lock instead take their turns as it is released. The block should start at its first
    write and end with the commit; its reads belong before it."""
    bind = session.get_bind()
    if bind.dialect.name != "sqlite":
        yield
        return
    with _SQLITE_WRITERS_GUARD:
        lock = _SQLITE_WRITERS.setdefault(str(bind.engine.url.database), threading.Lock())
    with lock:
        yield


def lock_for_transaction(session: Session, key: str) -> bool:
    """On PostgreSQL, hold a transaction-scoped advisory lock named by `key` (a 64-bit hash of
    it) until the session's transaction ends, so transactions of every process and host that
    lock the same key take turns (True). On SQLite nothing is locked (False): its writers take
    turns on the database's one write lock, which a transaction holds from its first write, so
    a caller that must serialise writes first."""
    if session.get_bind().dialect.name != "postgresql":
        return False
    lock_id = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big", signed=True)
    session.execute(select(func.pg_advisory_xact_lock(lock_id)))
    return True


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False)


@contextmanager
def open_database(url: str) -> Iterator[sessionmaker[Session]]:
    """An engine for `url` for the length of a `with` block, as its session factory; the engine
    is disposed of afterwards. For one-off processes (the CLI's commands):

        with open_database(settings.database_url) as sessions, sessions() as session:
            ...
    """
    engine = make_engine(url)
    try:
        yield make_session_factory(engine)
    finally:
        engine.dispose()


def database_is_up(engine: Engine) -> bool:
    """True when a trivial query succeeds right now."""
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
        return True
    except Exception:
        return False


def alembic_config(url: str) -> Config:
    """The project's Alembic configuration pointed at `url` (whatever the working directory)."""
    config = Config(str(PROJECT_ROOT / "alembic.ini"))
    config.set_main_option("script_location", str(PROJECT_ROOT / "migrations"))
    # ConfigParser interpolation would read a "%" in a password as a reference.
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    config.attributes["configure_logging"] = False
    return config


def migrate(url: str, revision: str = "head") -> None:
    """Bring the database at `url` to `revision` (default: the newest)."""
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str = "base") -> None:
    command.downgrade(alembic_config(url), revision)


def updated_rows(result: Result[*tuple[Any, ...]]) -> int:
    """The rows an UPDATE or DELETE statement matched: a DML statement's result is a
    `CursorResult`, though `Session.execute` is typed as returning a plain `Result`."""
    return cast(CursorResult[*tuple[Any, ...]], result).rowcount
