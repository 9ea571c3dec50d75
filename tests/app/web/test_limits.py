"""The sliding-window limiter (`app.web.limits`): the same semantics in memory and in the
database (SQLite and PostgreSQL), counted once across limiters on one database (as several web
processes and hosts hold one each), exact under concurrent takes on PostgreSQL, its expired rows
deleted, its keys stored hashed."""

from __future__ import annotations

import threading
from collections.abc import Callable

import pytest
from sqlalchemy import Engine, func, select

from app.db import make_engine
from app.models import LimitEvent
from app.web.limits import (
    DatabaseWindowLimiter,
    MemoryWindowLimiter,
    SlidingWindowLimiter,
    make_limiter,
)

Clock = list[float]
MakeLimiter = Callable[[int, float, Clock], SlidingWindowLimiter]


@pytest.fixture(params=["memory", "database"])
def make(request: pytest.FixtureRequest, migrated_engine: Engine) -> MakeLimiter:
    """A limiter of either implementation (the database one on SQLite and on PostgreSQL) on a
    clock the test moves."""

    def build(limit: int, window_s: float, clock: Clock) -> SlidingWindowLimiter:
        if request.param == "memory":
            return MemoryWindowLimiter(limit, window_s, clock=lambda: clock[0])
        return DatabaseWindowLimiter(
            migrated_engine, "test", limit, window_s, clock=lambda: clock[0]
        )

    return build


def rows(engine: Engine) -> list[tuple[str, str, float]]:
    with engine.connect() as connection:
        return [
            (row.scope, row.key_hash, row.at)
            for row in connection.execute(select(LimitEvent).order_by(LimitEvent.id))
        ]


def test_failures_leave_the_window_one_window_after_they_happened(make: MakeLimiter) -> None:
    clock = [1000.0]
    limiter = make(2, 60, clock)
    limiter.record("ip|a")
    clock[0] += 30
    limiter.record("ip|a")
    assert limiter.retry_after("ip|a") == pytest.approx(30)
    assert limiter.retry_after("ip|b") == 0
    clock[0] += 30  # the first failure is exactly one window old: it has left
    assert limiter.retry_after("ip|a") == 0
    clock[0] += 60
    assert limiter.retry_after("ip|a") == 0


def test_the_throttle_refuses_from_the_limit_on_until_the_oldest_failure_leaves(
    make: MakeLimiter,
) -> None:
    clock = [0.0]
    limiter = make(3, 10, clock)
    for _ in range(2):
        limiter.record("k")
        clock[0] += 1
    assert limiter.retry_after("k") == 0  # two failures of three allowed
    limiter.record("k")
    assert limiter.retry_after("k") == pytest.approx(8)  # the first failure leaves at t = 10
    assert limiter.retry_after("other") == 0
    clock[0] = 10.0
    assert limiter.retry_after("k") == 0
    limiter.record("k")
    assert limiter.retry_after("k") == pytest.approx(1)
    limiter.reset("k")
    assert limiter.retry_after("k") == 0


def test_take_counts_up_to_the_limit_and_a_refused_take_counts_nothing(
    make: MakeLimiter,
) -> None:
    clock = [500.0]
    limiter = make(3, 60, clock)
    taken = []
    for _ in range(3):
        taken.append(limiter.take("10.0.0.1"))
        clock[0] += 10
    assert taken == [0, 0, 0]
    assert limiter.take("10.0.0.1") == pytest.approx(30)  # the first leaves at 560, now 530
    assert limiter.take("10.0.0.2") == 0
    clock[0] = 560.0
    assert limiter.take("10.0.0.1") == 0  # refused takes were not counted: one place is free
    assert limiter.take("10.0.0.1") == pytest.approx(10)


def test_the_wait_is_never_zero_while_refused(make: MakeLimiter) -> None:
    clock = [0.0]
    limiter = make(1, 5, clock)
    assert limiter.take("k") == 0
    clock[0] = 5.0 - 1e-9
    assert 0 < limiter.take("k") <= 0.001


def test_limiters_on_one_database_count_the_same_events(migrated_engine: Engine) -> None:
    # Two limiters of one scope, as two web processes (or hosts) hold them, each with its own
    # engine: together they allow the limit once.
    other_engine = make_engine(str(migrated_engine.url.render_as_string(hide_password=False)))
    try:
        clock = [100.0]
        first = DatabaseWindowLimiter(migrated_engine, "joins", 3, 60, clock=lambda: clock[0])
        second = DatabaseWindowLimiter(other_engine, "joins", 3, 60, clock=lambda: clock[0])
        assert [first.take("a"), second.take("a"), first.take("a")] == [0, 0, 0]
        assert second.take("a") > 0 and first.take("a") > 0
        # Another scope counts apart.
        third = DatabaseWindowLimiter(other_engine, "participants", 3, 60, clock=lambda: clock[0])
        assert third.take("a") == 0
        # A reset by one forgets the key for all.
        first.reset("a")
        assert second.take("a") == 0
    finally:
        other_engine.dispose()


def test_concurrent_takes_from_many_connections_allow_exactly_the_limit(
    migrated_engine: Engine,
) -> None:
    # 12 threads with an engine each (12 processes' worth of connections) take the same key at
    # once; on PostgreSQL the advisory lock has them take turns, so exactly `limit` succeed.
    url = migrated_engine.url.render_as_string(hide_password=False)
    threads_n, limit = 12, 5
    engines = [make_engine(url) for _ in range(threads_n)]
    limiters = [DatabaseWindowLimiter(engine, "participants", limit, 60) for engine in engines]
    barrier = threading.Barrier(threads_n)
    waits: list[float] = []
    guard = threading.Lock()

    def take(limiter: DatabaseWindowLimiter) -> None:
        # A first query outside the count, so the connection is open before the barrier.
        limiter.retry_after("other")
        barrier.wait()
        wait = limiter.take("203.0.113.5")
        with guard:
            waits.append(wait)

    try:
        for _ in range(3):
            for limiter in limiters:
                limiter.reset("203.0.113.5")
            waits.clear()
            threads = [threading.Thread(target=take, args=(limiter,)) for limiter in limiters]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(timeout=60)
            assert (
                sorted(wait == 0 for wait in waits)
                == [False] * (threads_n - limit) + [True] * limit
            )
            with migrated_engine.connect() as connection:
                counted = connection.scalar(select(func.count()).select_from(LimitEvent))
            assert counted == limit
    finally:
        for engine in engines:
            engine.dispose()


def test_expired_events_are_deleted_and_keys_are_stored_hashed(migrated_engine: Engine) -> None:
    clock = [1000.0]
    limiter = DatabaseWindowLimiter(migrated_engine, "participants", 5, 60, clock=lambda: clock[0])
    logins = DatabaseWindowLimiter(migrated_engine, "login", 5, 300, clock=lambda: clock[0])
    limiter.take("198.51.100.7")
    logins.record("198.51.100.7|someone@example.org")
    clock[0] += 30
    limiter.take("198.51.100.8")
    stored = rows(migrated_engine)
    assert len(stored) == 3
    assert all(len(key_hash) == 64 and "198.51" not in key_hash for _, key_hash, _ in stored)
    clock[0] += 31  # the first participant event left its window; the login's has not
    limiter.take("198.51.100.9")
    remaining = [(scope, at) for scope, _, at in rows(migrated_engine)]
    assert remaining == [("login", 1000.0), ("participants", 1030.0), ("participants", 1061.0)]


def test_a_scope_must_fit_its_column(migrated_engine: Engine) -> None:
    with pytest.raises(ValueError, match="scope is 1 to 32 characters"):
        DatabaseWindowLimiter(migrated_engine, "x" * 33, 1, 1)


def test_the_web_process_shares_limits_through_postgresql_and_keeps_them_in_memory_on_sqlite(
    migrated_engine: Engine,
) -> None:
    limiter = make_limiter(migrated_engine, "participants", 30, 60)
    if migrated_engine.dialect.name == "sqlite":
        assert isinstance(limiter, MemoryWindowLimiter)
    else:
        assert isinstance(limiter, DatabaseWindowLimiter)
    assert (limiter.limit, limiter.window_s) == (30, 60)
