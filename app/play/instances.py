"""Which web server processes are alive: one `server_instances` row per process, kept fresh by a
heartbeat, so that several processes (on one host or several) share one database safely.

Every web process writes its instance id on the episodes it runs (`episodes.server_instance`).
A `running` episode whose owner is dead is an orphan: the sweep marks it `interrupted`
(`app.play.recorder.interrupt_orphaned_episodes`), and a participant may resume it on another
process by replay (`app.play.rebuild`). An owner is alive while its row exists, its heartbeat is
younger than `stale_after_s`, and, when it runs on this host, its process id is still a running
process (a SIGKILLed process is known dead at once, without waiting for its heartbeat to go
stale). Hosts compare heartbeats by their own clocks: keep them synchronised (NTP).

`InstanceHeartbeat` is the web process's side: it inserts the row at start, refreshes it every
`every_s` on its own thread, runs the orphan sweep every `sweep_every_s` (so the episodes of a
process that died are marked even when no process restarts), and deletes the row when it
stops.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Callable, Iterable
from datetime import UTC, datetime, timedelta
from pathlib import Path

from sqlalchemy import delete, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.db import updated_rows
from app.models import ServerInstance

log = logging.getLogger(__name__)

HEARTBEAT_EVERY_S = 1.0
STALE_AFTER_S = 5.0
"""A heartbeat older than this marks its process dead (on another host, the only sign)."""
SWEEP_EVERY_S = 10.0


def this_host() -> str:
    return socket.gethostname()[:255]


def process_is_running(pid: int) -> bool:
    """Whether a process with this id runs on this host (signal 0 checks without sending). A
    zombie (dead, not yet reaped by its parent, e.g. `humanlike run` between two polls) is not
    running: Linux's /proc tells."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        pass
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:  # no /proc (not Linux), or it went meanwhile
        return not Path("/proc/self").exists()
    # "pid (command) state ...": the command may hold spaces and parentheses.
    return stat.rpartition(")")[2].split()[0] != "Z"


def live_instances(
    session: Session,
    own_id: str,
    stale_after_s: float = STALE_AFTER_S,
    ids: Iterable[str] | None = None,
) -> set[str]:
    """The ids of the live server processes (of `ids`, if given), this one included."""
    query = select(ServerInstance.id, ServerInstance.host, ServerInstance.pid).where(
        ServerInstance.heartbeat_at >= datetime.now(UTC) - timedelta(seconds=stale_after_s)
    )
    if ids is not None:
        query = query.where(ServerInstance.id.in_(list(ids)))
    host = this_host()
    alive = {own_id}
    for instance_id, instance_host, pid in session.execute(query):
        if instance_host == host and (pid == os.getpid() or not process_is_running(pid)):
            # Our own pid under another id: a restarted container reusing the dead one's pid.
            continue
        alive.add(instance_id)
    return alive


def instance_is_alive(
    session: Session, instance_id: str | None, own_id: str, stale_after_s: float = STALE_AFTER_S
) -> bool:
    if instance_id is None:
        return False
    return instance_id in live_instances(session, own_id, stale_after_s, ids=[instance_id])


class InstanceHeartbeat:
    """This process's `server_instances` row: inserted by `start`, refreshed every `every_s` on
    a thread that also calls `sweep` every `sweep_every_s`, deleted by `stop`."""

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        instance_id: str,
        *,
        every_s: float = HEARTBEAT_EVERY_S,
        sweep: Callable[[], object] | None = None,
        sweep_every_s: float = SWEEP_EVERY_S,
    ) -> None:
        self.session_factory = session_factory
        self.instance_id = instance_id
        self.every_s = every_s
        self.sweep = sweep
        self.sweep_every_s = sweep_every_s
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Insert the row (a database outage is waited out by the thread) and start beating."""
        try:
            self._register()
        except SQLAlchemyError as error:
            log.warning("cannot register server instance %s yet: %s", self.instance_id, error)
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop beating and delete the row (the process's episodes have ended by now)."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        try:
            with self.session_factory() as session, session.begin():
                session.execute(delete(ServerInstance).where(ServerInstance.id == self.instance_id))
        except SQLAlchemyError as error:
            log.warning("cannot remove server instance %s: %s", self.instance_id, error)

    def _register(self) -> None:
        now = datetime.now(UTC)
        with self.session_factory() as session, session.begin():
            row = session.get(ServerInstance, self.instance_id)
            if row is None:
                session.add(
                    ServerInstance(
                        id=self.instance_id,
                        host=this_host(),
                        pid=os.getpid(),
                        started_at=now,
                        heartbeat_at=now,
                    )
                )
            else:
                row.heartbeat_at = now

    def beat(self) -> None:
        """Refresh the heartbeat (re-inserting the row if it is gone, e.g. after an outage)."""
        with self.session_factory() as session, session.begin():
            refreshed = updated_rows(
                session.execute(
                    update(ServerInstance)
                    .where(ServerInstance.id == self.instance_id)
                    .values(heartbeat_at=datetime.now(UTC))
                )
            )
        if not refreshed:
            self._register()

    def _run(self) -> None:
        since_sweep = 0.0
        while not self._stopping.wait(self.every_s):
            try:
                self.beat()
            except SQLAlchemyError as error:
                log.warning("heartbeat of server instance %s failed: %s", self.instance_id, error)
                continue
            since_sweep += self.every_s
            if self.sweep is not None and since_sweep >= self.sweep_every_s:
                since_sweep = 0.0
                try:
                    self.sweep()
                except SQLAlchemyError as error:
                    log.warning("orphan sweep failed: %s", error)
