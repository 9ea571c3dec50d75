"""The per-address game caps counted across web processes and hosts: one `game_places` row per
participant's game that runs or waits paused, by the SHA-256 of its client address.

The hub (`app.play.hub.PlayHub`, given a `SharedPlaces`) takes a place before a participant's
game starts (`take`: refused when the address runs `limit` games on all live processes), marks
it paused when the socket drops and running when it is resumed, releases it when the game ends,
and asks how many games of the address wait paused on other processes (`paused_elsewhere`) to
keep `HUMANLIKE_PLAY_PAUSED_PER_ADDRESS` across them. A place counts only while its process's
heartbeat is fresh (`app.play.instances`), and goes with its process's `server_instances` row
(the foreign key cascades), so a dead process's games stop counting within the heartbeat's
staleness and their rows go at the sweep that removes the process.

`take` is one transaction that serialises the address: on PostgreSQL an advisory lock on it
(`app.db.lock_for_transaction`) before the count; on SQLite the insert comes first (it holds
the database's write lock until the commit) and is deleted again when it was one too many.
Every call does database I/O: the hub runs them on one thread of its own, in order.
"""

from __future__ import annotations

import hashlib
import time
import uuid
from datetime import UTC, datetime, timedelta

from sqlalchemy import delete, func, insert, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.db import lock_for_transaction, one_writer
from app.models import GamePlace, ServerInstance
from app.play.instances import STALE_AFTER_S


def new_place() -> str:
    return uuid.uuid4().hex


def address_hash(address: str) -> str:
    """How a place names its address: addresses stay out of the table."""
    return hashlib.sha256(address.encode()).hexdigest()


class SharedPlaces:
    """This process's side of the `game_places` table (see the module's docstring)."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        instance_id: str,
        stale_after_s: float = STALE_AFTER_S,
    ) -> None:
        self.session_factory = session_factory
        self.instance_id = instance_id
        self.stale_after_s = stale_after_s

    def _count(self, session: Session, hashed: str, *, paused: bool) -> int:
        """Places of the address on live processes, running or paused."""
        fresh = datetime.now(UTC) - timedelta(seconds=self.stale_after_s)
        query = (
            select(func.count())
            .select_from(GamePlace)
            .join(ServerInstance, ServerInstance.id == GamePlace.server_instance)
            .where(GamePlace.address_hash == hashed, ServerInstance.heartbeat_at >= fresh)
        )
        if paused:
            query = query.where(
                GamePlace.paused_at.is_not(None), GamePlace.server_instance != self.instance_id
            )
        else:
            query = query.where(GamePlace.paused_at.is_(None))
        return int(session.scalar(query) or 0)

    def take(self, place: str, address: str, limit: int | None) -> bool:
        """Record the running game `place` of `address` unless the address runs `limit` games
        on the live processes already (None: no limit, a rebuilt game that ran before)."""
        hashed = address_hash(address)
        row = {"id": place, "server_instance": self.instance_id, "address_hash": hashed}
        with self.session_factory() as session, one_writer(session), session.begin():
            if lock_for_transaction(session, f"game_places|{hashed}"):
                if limit is not None and self._count(session, hashed, paused=False) >= limit:
                    return False
                session.execute(insert(GamePlace).values(**row))
                return True
            session.execute(insert(GamePlace).values(**row))
            if limit is not None and self._count(session, hashed, paused=False) > limit:
                session.execute(delete(GamePlace).where(GamePlace.id == place))
                return False
            return True

    def pause(self, place: str) -> None:
        self._set_paused(place, time.time())

    def resume(self, place: str) -> None:
        self._set_paused(place, None)

    def _set_paused(self, place: str, paused_at: float | None) -> None:
        with self.session_factory() as session, one_writer(session), session.begin():
            session.execute(
                update(GamePlace).where(GamePlace.id == place).values(paused_at=paused_at)
            )

    def release(self, place: str) -> None:
        with self.session_factory() as session, one_writer(session), session.begin():
            session.execute(delete(GamePlace).where(GamePlace.id == place))

    def paused_elsewhere(self, address: str) -> int:
        """Games of `address` waiting paused on the other live processes."""
        with self.session_factory() as session:
            return self._count(session, address_hash(address), paused=True)
