"""Scratch databases for the benchmarks: one fresh database a run (a SQLite file, or a new
PostgreSQL database on `HUMANLIKE_TEST_POSTGRES_URL`'s server), dropped after."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

POSTGRES_ADMIN = os.environ.get(
    "HUMANLIKE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
"""The PostgreSQL server the scratch databases are made on (the tests' server by default)."""
BACKENDS = ("sqlite", "postgresql")


def create_postgres_database(admin_url: str, prefix: str) -> str:
    """A new, empty database named `prefix` plus a random suffix; its URL."""
    name = f"{prefix}{uuid.uuid4().hex[:10]}"
    engine = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return make_url(admin_url).set(database=name).render_as_string(hide_password=False)


def drop_postgres_database(admin_url: str, url: str) -> None:
    """Drop the database of `url`, closing whatever connections are still open to it."""
    engine = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as connection:
        connection.execute(text(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)'))
    engine.dispose()


def scratch_database(backend: str, folder: Path, name: str = "humanlike") -> str:
    """The URL of an empty database of `backend`: `folder/name.db` on SQLite, a new database on
    `POSTGRES_ADMIN`'s server on PostgreSQL (`drop_scratch_database` removes it)."""
    if backend == "sqlite":
        return f"sqlite:///{folder / f'{name}.db'}"
    if backend == "postgresql":
        return create_postgres_database(POSTGRES_ADMIN, "humanlike_bench_")
    raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")


def drop_scratch_database(url: str) -> None:
    """Drop a scratch PostgreSQL database; a SQLite one goes with its folder."""
    if url.startswith("postgresql"):
        drop_postgres_database(POSTGRES_ADMIN, url)
