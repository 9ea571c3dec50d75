"""The PostgreSQL pool without a ping on every checkout (`app.db`): a connection in steady use
is handed out as it is, one that sat idle is pinged first, and one the server dropped meanwhile
(here: every connection cut by the TCP proxy of tests/app/test_health.py) is replaced before the
request that checks it out, which succeeds."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import Engine, text
from sqlalchemy.exc import OperationalError

from app import db
from app.db import make_engine
from tests.app.test_health import TcpProxy, proxied_postgres  # noqa: F401 (the fixture)


def counting_pings(engine: Engine, monkeypatch: pytest.MonkeyPatch) -> list[int]:
    pings: list[int] = []
    ping = engine.dialect.do_ping

    def counted(dbapi_connection: Any) -> bool:
        pings.append(1)
        return ping(dbapi_connection)

    monkeypatch.setattr(engine.dialect, "do_ping", counted)
    return pings


def select_one(engine: Engine) -> int:
    with engine.connect() as connection:
        return int(connection.execute(text("SELECT 1")).scalar_one())


def test_a_connection_in_steady_use_is_not_pinged_an_idle_one_is(
    proxied_postgres: tuple[str, TcpProxy],  # noqa: F811
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    url, _ = proxied_postgres
    engine = make_engine(url)
    try:
        pings = counting_pings(engine, monkeypatch)
        for _ in range(20):
            assert select_one(engine) == 1
        assert pings == []
        monkeypatch.setattr(db, "IDLE_PING_S", 0.0)  # every connection now counts as idle
        assert select_one(engine) == 1
        assert pings == [1]
    finally:
        engine.dispose()


@pytest.mark.parametrize("idle_ping_s", [0.0, 3600.0])
def test_a_connection_cut_while_idle_is_replaced_before_use(
    proxied_postgres: tuple[str, TcpProxy],  # noqa: F811
    monkeypatch: pytest.MonkeyPatch,
    idle_ping_s: float,
) -> None:
    # 0: the idle connection is pinged, found dead and replaced, and the query succeeds. 3600:
    # it is handed out unpinged (as a connection in steady use would be), and the query fails:
    # what the ping is there for.
    url, proxy = proxied_postgres
    engine = make_engine(url)
    try:
        assert select_one(engine) == 1
        proxy.stop()
        proxy.start()
        monkeypatch.setattr(db, "IDLE_PING_S", idle_ping_s)
        if idle_ping_s == 0.0:
            assert select_one(engine) == 1
        else:
            with pytest.raises(OperationalError):
                select_one(engine)
            assert select_one(engine) == 1  # the pool replaced its connections after the failure
    finally:
        engine.dispose()


def test_the_pool_recycles_old_connections_and_hands_out_the_latest_first() -> None:
    engine = make_engine("postgresql+psycopg://nobody@127.0.0.1:1/none")
    assert engine.pool._recycle == db.POOL_RECYCLE_S  # type: ignore[attr-defined]
    assert engine.pool._pool.use_lifo  # type: ignore[attr-defined]
    engine.dispose()
