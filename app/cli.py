"""The `humanlike` command line.

    humanlike run                       migrate, create the first admin, serve + one worker
                                        (the worker restarted when it dies)
    humanlike serve                     migrate, create the first admin, serve (no worker)
    humanlike run|serve --web-processes N    N web processes behind nginx (PostgreSQL only)
    humanlike worker [--once]           claim and run jobs until SIGTERM/SIGINT
    humanlike migrate [--revision REV]  apply the database migrations
    humanlike users add EMAIL --role admin|experimenter [--password-stdin]
    humanlike users list
    humanlike users deactivate EMAIL    deactivate an account, ending its logins
    humanlike users activate EMAIL      reactivate it (it logs in afresh)
    humanlike users set-role EMAIL --role admin|experimenter
    humanlike users set-password EMAIL [--password-stdin]   (ends its logins)
    humanlike jobs run|submit|list|show|wait|cancel|kinds ...    (app.tasks.commands)
    humanlike policies list|show|import|export ...               (app.tasks.commands)
    humanlike studies create|open|close|list|show ...             (app.study.commands)
    humanlike export labels|summary|participants --study S --out P  (app.study.commands)

Every command reads the `HUMANLIKE_*` settings (`app.settings`); a malformed value stops it with
a message naming the variable (exit status 2).

Adding commands: a capability's `commands` module has `add_commands(subparsers)` (it adds its
parsers, each with `set_defaults(handler=function)`; a handler takes the parsed
`argparse.Namespace`, returns an exit status and raises `app.cli_support.CommandError` for a
refusal); `build_parser` imports it and calls it (`app.play.commands`, `app.tasks.commands`).
Keep heavy imports (torch) inside the handlers so `humanlike --help` stays fast.
"""

from __future__ import annotations

import argparse
import getpass
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError

from app import artifact_commands
from app.artifacts import served_root
from app.cli_support import CommandError
from app.db import migrate, open_database
from app.jobs.worker import Worker, release_jobs_of
from app.models import AuditLog, Role, User
from app.play import commands as play_commands
from app.settings import Settings, SettingsError, get_settings
from app.study import commands as study_commands
from app.tasks import KINDS
from app.tasks import commands as job_commands
from app.web.proxy import (
    find_proxy_binary,
    nginx_command,
    with_proxy_trusted,
    write_nginx_config,
)
from app.web.security import (
    AccountError,
    activate_user,
    admin_exists,
    create_user,
    deactivate_user,
    generate_password,
    set_password,
    set_role,
)
from app.web.server import serve

PASSWORD_ENV = "HUMANLIKE_USER_PASSWORD"
STOP_TIMEOUT_S = 15.0
PR_SET_PDEATHSIG = 1
WORKER_RESTART_FIRST_S = 1.0
WORKER_RESTART_MAX_S = 60.0
WORKER_HEALTHY_AFTER_S = 60.0
WEB_RESTART_S = 1.0

log = logging.getLogger("humanlike")


def public_url(url: str) -> str:
    return make_url(url).render_as_string(hide_password=True)


def migrate_database(settings: Settings, revision: str = "head") -> None:
    try:
        migrate(settings.database_url, revision)
    except OperationalError as error:
        raise CommandError(
            f"cannot reach the database at {public_url(settings.database_url)}: {error.orig}"
        ) from None


def ensure_first_admin(settings: Settings) -> str | None:
    """Create the admin account when there is none; the generated password, if one was made."""
    with open_database(settings.database_url) as sessions, sessions() as session:
        if admin_exists(session):
            return None
        password = settings.admin_password or generate_password()
        try:
            create_user(session, settings.admin_email, password, Role.ADMIN)
        except AccountError as error:
            raise CommandError(f"cannot create the first admin: {error}") from None
        session.commit()
        return None if settings.admin_password else password


def prepare(settings: Settings) -> None:
    """What every server start does first: data directories, migrations, the first admin, and
    the warning of insecure login cookies (`Settings.cookie_warning`)."""
    warning = settings.cookie_warning()
    if warning is not None:
        print(f"humanlike: warning: {warning}", file=sys.stderr, flush=True)
    settings.ensure_dirs()
    migrate_database(settings)
    generated = ensure_first_admin(settings)
    if generated is not None:
        print(
            f"Created the first admin account {settings.admin_email} with the password "
            f"{generated} (shown only this once; set HUMANLIKE_ADMIN_PASSWORD to choose one).",
            flush=True,
        )


def web_command() -> list[str]:
    """The web service (`app.web.server`: uvicorn as `humanlike serve` runs it)."""
    return [sys.executable, "-m", "app.web.server"]


def worker_command(worker_id: str | None = None) -> list[str]:
    return [sys.executable, "-m", "app.cli", "worker", *(["--id", worker_id] if worker_id else [])]


def die_with_parent(parent_pid: int) -> Callable[[], None]:
    """A `preexec_fn`: the child gets SIGTERM when its parent dies, even by SIGKILL (Linux's
    `PR_SET_PDEATHSIG`, through ctypes), so `humanlike run`'s children never outlive it. On
    other systems it does nothing."""

    def arrange() -> None:
        if not sys.platform.startswith("linux"):
            return
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent_pid:  # the parent died before the prctl
            os.kill(os.getpid(), signal.SIGTERM)

    return arrange


def start_child(command: list[str], env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    # Own process group: a terminal's Ctrl-C reaches only `humanlike run`, which stops each
    # child exactly once (a second SIGINT would make uvicorn skip its graceful shutdown).
    return subprocess.Popen(
        command, process_group=0, preexec_fn=die_with_parent(os.getpid()), env=env
    )


def free_loopback_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def web_processes_wanted(args: argparse.Namespace, settings: Settings) -> int:
    """`--web-processes`, else `HUMANLIKE_WEB_PROCESSES`; `CommandError` for a number the
    service cannot run (SQLite is one process's embedded database)."""
    wanted = args.web_processes if args.web_processes is not None else settings.web_processes
    if wanted < 1:
        raise CommandError(f"--web-processes must be at least 1, not {wanted}")
    if wanted > 1 and settings.is_sqlite:
        raise CommandError(
            f"{wanted} web processes need PostgreSQL: SQLite stays one web process's embedded "
            "database. Set HUMANLIKE_DATABASE_URL to a PostgreSQL URL (e.g. "
            "postgresql+psycopg://user:pass@host:5432/humanlike) or run one web process"
        )
    return wanted


class WebTier:
    """The web service as children of `humanlike run` or `serve`: one web process on
    `HUMANLIKE_HOST:HUMANLIKE_PORT` as before, or (`processes` > 1) that many web processes on
    loopback ports behind nginx on that address (`app.web.proxy`). A web process of several that
    dies is started again on its port (its players resume on the others meanwhile, and there
    again once it is back); the tier is down when its only web process or its proxy exits."""

    def __init__(self, settings: Settings, processes: int, proxy_binary: str | None) -> None:
        self.settings = settings
        self.processes = processes
        self.proxy_binary = proxy_binary
        self.web: list[subprocess.Popen[bytes]] = []
        self.ports: list[int] = []
        self.proxy: subprocess.Popen[bytes] | None = None
        self._restart_at: dict[int, float] = {}

    def start(self) -> None:
        if self.processes == 1:
            self.web = [start_child(web_command())]
            return
        assert self.proxy_binary is not None
        self.settings.resolved_secret_key()  # made once here, not raced by the web processes
        self.ports = [free_loopback_port() for _ in range(self.processes)]
        self.web = [self._start_web(port) for port in self.ports]
        config = write_nginx_config(
            self.settings.data_dir,
            self.settings.host,
            self.settings.port,
            [("127.0.0.1", port) for port in self.ports],
            served_root(self.settings),
        )
        self.proxy = start_child(nginx_command(self.proxy_binary, config))
        for index, (child, port) in enumerate(zip(self.web, self.ports, strict=True)):
            print(f"web process {index + 1}: pid {child.pid} on 127.0.0.1:{port}", flush=True)
        print(f"proxy: nginx pid {self.proxy.pid} ({config})", flush=True)

    def _start_web(self, port: int) -> subprocess.Popen[bytes]:
        env = {
            **os.environ,
            "HUMANLIKE_HOST": "127.0.0.1",
            "HUMANLIKE_PORT": str(port),
            "HUMANLIKE_TRUSTED_PROXIES": with_proxy_trusted(self.settings.trusted_proxies),
            "HUMANLIKE_ACCEL_REDIRECT": "true",
        }
        return start_child(web_command(), env)

    def down(self) -> str | None:
        """Why the tier is down (its only web process or its proxy exited), else None; restarts
        a dead web process of several, 1 s after it died."""
        if self.processes == 1:
            status = self.web[0].poll()
            return None if status is None else f"the web service exited with status {status}"
        assert self.proxy is not None
        if self.proxy.poll() is not None:
            return f"the proxy exited with status {self.proxy.returncode}"
        now = time.monotonic()
        for index, child in enumerate(self.web):
            if child.poll() is None:
                continue
            if index not in self._restart_at:
                self._restart_at[index] = now + WEB_RESTART_S
                print(
                    f"humanlike: web process {index + 1} (pid {child.pid}) exited with status "
                    f"{child.returncode}; it starts again in {WEB_RESTART_S:.0f} s",
                    file=sys.stderr,
                    flush=True,
                )
            elif now >= self._restart_at[index]:
                del self._restart_at[index]
                self.web[index] = self._start_web(self.ports[index])
                print(
                    f"web process {index + 1}: pid {self.web[index].pid} on "
                    f"127.0.0.1:{self.ports[index]}",
                    flush=True,
                )
        return None

    def children(self) -> list[subprocess.Popen[bytes]]:
        return [*self.web, *([self.proxy] if self.proxy is not None else [])]


def release_dead_worker(settings: Settings, worker_id: str) -> None:
    """Requeue (or fail, after max_attempts) the jobs a dead worker held, at once."""
    try:
        with open_database(settings.database_url) as sessions:
            release_jobs_of(sessions, worker_id)
    except OperationalError as error:  # the next worker's stale check will do it
        log.warning("could not release the jobs of worker %s: %s", worker_id, error)


def command_run(args: argparse.Namespace) -> int:
    """The web service and one worker as child processes, supervised.

    Ctrl-C or SIGTERM stops both (exit 0). If the web service exits, the worker is stopped and
    the command exits 1. If the worker dies (killed, out of memory, a native crash inside a job)
    the web service goes on serving: the dead worker's jobs are requeued or failed at once
    (`release_jobs_of`, by their `max_attempts`), and a new worker starts after a pause that
    doubles from 1 s to 60 s while workers keep dying young (under 60 s). Both children get
    SIGTERM if this process dies, even by SIGKILL (`die_with_parent`).

    `--web-processes N` (or `HUMANLIKE_WEB_PROCESSES`) > 1 runs N web processes behind nginx
    (`WebTier`, `app.web.proxy`): PostgreSQL only, and nginx must be installed (both refused
    with a message saying so before anything starts)."""
    settings = get_settings()
    processes = web_processes_wanted(args, settings)
    proxy_binary = None
    if processes > 1:
        proxy_binary = find_proxy_binary(settings.proxy_binary)
    prepare(settings)
    print(f"HumanLike on http://{settings.host}:{settings.port} (Ctrl-C stops)", flush=True)
    tier = WebTier(settings, processes, proxy_binary)
    tier.start()
    stop_requested = False

    def request_stop(_signum: int, _frame: Any) -> None:
        nonlocal stop_requested
        stop_requested = True

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    worker: subprocess.Popen[bytes] | None = None
    worker_id = ""
    generation = 0
    worker_started_at = 0.0
    restart_at: float | None = None if args.no_worker else 0.0
    delay = 0.0
    down = tier.down()
    while not stop_requested and down is None:
        now = time.monotonic()
        if worker is not None and worker.poll() is not None:
            lived_s = now - worker_started_at
            delay = (
                WORKER_RESTART_FIRST_S
                if lived_s >= WORKER_HEALTHY_AFTER_S or delay == 0.0
                else min(delay * 2, WORKER_RESTART_MAX_S)
            )
            print(
                f"humanlike: the worker exited with status {worker.returncode} after "
                f"{lived_s:.0f} s; a new one starts in {delay:.0f} s",
                file=sys.stderr,
                flush=True,
            )
            release_dead_worker(settings, worker_id)
            worker, restart_at = None, now + delay
        if worker is None and restart_at is not None and now >= restart_at:
            generation += 1
            worker_id = f"{socket.gethostname()}:run{os.getpid()}:{generation}"
            worker, worker_started_at, restart_at = (
                start_child(worker_command(worker_id)),
                now,
                None,
            )
        time.sleep(0.2)
        down = tier.down()
    stop_children([*tier.children(), *([worker] if worker is not None else [])])
    if stop_requested:
        print("HumanLike stopped.", flush=True)
        return 0
    print(f"humanlike: {down}", file=sys.stderr)
    return 1


def stop_children(children: Sequence[subprocess.Popen[Any]]) -> None:
    """SIGTERM every child still running, then wait; SIGKILL what outlives the timeout."""
    for child in children:
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for child in children:
        try:
            child.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def command_serve(args: argparse.Namespace) -> int:
    """The web service alone, in this process; with `--web-processes N` > 1 (or
    `HUMANLIKE_WEB_PROCESSES`), N web processes behind nginx, supervised as `run` does."""
    settings = get_settings()
    if web_processes_wanted(args, settings) > 1:
        args.no_worker = True
        return command_run(args)
    prepare(settings)
    serve(settings)
    return 0


def command_worker(args: argparse.Namespace) -> int:
    settings = get_settings()
    settings.ensure_dirs()
    with open_database(settings.database_url) as sessions:
        worker = Worker(settings, sessions, KINDS, worker_id=args.id)
        if args.once:
            worker.run_once()
        else:
            worker.install_signal_handlers()
            worker.run_forever()
    return 0


def command_migrate(args: argparse.Namespace) -> int:
    settings = get_settings()
    settings.ensure_dirs()
    migrate_database(settings, args.revision)
    print(f"database at {public_url(settings.database_url)} is at revision {args.revision}")
    return 0


def read_new_password(args: argparse.Namespace) -> str:
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    elif os.environ.get(PASSWORD_ENV):
        password = os.environ[PASSWORD_ENV]
    elif sys.stdin.isatty():
        password = getpass.getpass("Password: ")
        if getpass.getpass("Repeat the password: ") != password:
            raise CommandError("the passwords differ")
    else:
        raise CommandError(
            f"no password: pass --password-stdin, set {PASSWORD_ENV}, or run in a terminal"
        )
    return password


def command_users_add(args: argparse.Namespace) -> int:
    settings = get_settings()
    password = read_new_password(args)
    try:
        with open_database(settings.database_url) as sessions, sessions() as session:
            user = create_user(session, args.email, password, args.role)
            session.commit()
            print(f"added {user.role.value} {user.email}")
    except AccountError as error:
        raise CommandError(str(error)) from None
    return 0


def _account(session: Any, email: str) -> User:
    user = session.scalar(select(User).where(User.email == email.strip().lower()))
    if user is None:
        raise CommandError(f"no account {email}")
    return user


def change_account(
    email: str, action: str, change: Callable[[Any, User, dict[str, Any]], str]
) -> int:
    """One change to the account `email`: `change(session, user, detail)` makes it and returns
    the line to print (adding to `detail` what the audit log should keep); then the change is
    audit-logged as `action`, from the command line, and committed. An `AccountError` the change
    raises is the command's refusal."""
    with open_database(get_settings().database_url) as sessions, sessions() as session:
        user = _account(session, email)
        detail: dict[str, Any] = {"cli": True}
        try:
            line = change(session, user, detail)
        except AccountError as error:
            raise CommandError(str(error)) from None
        session.add(AuditLog(action=action, target=user.email, detail=detail))
        session.commit()
        print(line)
    return 0


def command_users_deactivate(args: argparse.Namespace) -> int:
    def deactivate(session: Any, user: User, detail: dict[str, Any]) -> str:
        return f"deactivated {user.email} ({deactivate_user(session, user)} logins ended)"

    return change_account(args.email, "user.deactivate", deactivate)


def command_users_activate(args: argparse.Namespace) -> int:
    def activate(session: Any, user: User, detail: dict[str, Any]) -> str:
        activate_user(user)
        return f"reactivated {user.email}; it logs in afresh"

    return change_account(args.email, "user.activate", activate)


def command_users_set_role(args: argparse.Namespace) -> int:
    def change_role(session: Any, user: User, detail: dict[str, Any]) -> str:
        detail.update({"from": user.role.value, "to": args.role})
        set_role(session, user, args.role)
        return f"{user.email} is now {args.role} (was {detail['from']})"

    return change_account(args.email, "user.role", change_role)


def command_users_set_password(args: argparse.Namespace) -> int:
    password = read_new_password(args)
    with open_database(get_settings().database_url) as sessions, sessions() as session:
        user = _account(session, args.email)
        try:
            set_password(session, user, password)
        except AccountError as error:
            raise CommandError(str(error)) from None
        session.add(AuditLog(action="user.password", target=user.email, detail={"cli": True}))
        session.commit()
        print(f"changed the password of {user.email}; its logins ended")
    return 0


def command_users_list(args: argparse.Namespace) -> int:
    with open_database(get_settings().database_url) as sessions, sessions() as session:
        for user in session.scalars(select(User).order_by(User.email)):
            state = "active" if user.active else "inactive"
            print(f"{user.email}\t{user.role.value}\t{state}")
    return 0


def add_web_processes_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--web-processes",
        type=int,
        metavar="N",
        help="N web processes behind an nginx reverse proxy on HUMANLIKE_HOST:HUMANLIKE_PORT "
        "(PostgreSQL only; default HUMANLIKE_WEB_PROCESSES, 1: one process, no proxy)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="humanlike",
        description="HumanLike: record people playing, train human-like agents, run "
        "double-blind human-or-machine studies. Configured by HUMANLIKE_* variables.",
    )
    subparsers = parser.add_subparsers(title="commands", dest="command", required=True)

    run = subparsers.add_parser("run", help="migrate, create the first admin, serve + one worker")
    run.add_argument("--no-worker", action="store_true", help="start the web service only")
    add_web_processes_argument(run)
    run.set_defaults(handler=command_run)

    serve = subparsers.add_parser("serve", help="migrate, create the first admin, serve only")
    add_web_processes_argument(serve)
    serve.set_defaults(handler=command_serve)

    worker = subparsers.add_parser("worker", help="claim and run queued jobs")
    worker.add_argument("--once", action="store_true", help="run at most one job, then exit")
    worker.add_argument("--id", help="worker id recorded on claimed jobs (default host:pid:rand)")
    worker.set_defaults(handler=command_worker)

    migrate_parser = subparsers.add_parser("migrate", help="apply the database migrations")
    migrate_parser.add_argument("--revision", default="head", help="target (default: head)")
    migrate_parser.set_defaults(handler=command_migrate)

    users = subparsers.add_parser("users", help="manage staff accounts")
    users_commands = users.add_subparsers(dest="users_command", required=True)
    add = users_commands.add_parser("add", help="add an account")
    add.add_argument("email")
    add.add_argument("--role", required=True, choices=[role.value for role in Role])
    add.add_argument(
        "--password-stdin",
        action="store_true",
        help=f"read the password from the first line of stdin (else {PASSWORD_ENV}, else ask)",
    )
    add.set_defaults(handler=command_users_add)
    users_commands.add_parser("list", help="list accounts").set_defaults(handler=command_users_list)
    deactivate = users_commands.add_parser(
        "deactivate", help="deactivate an account and end its logins"
    )
    deactivate.add_argument("email")
    deactivate.set_defaults(handler=command_users_deactivate)
    activate = users_commands.add_parser(
        "activate", help="reactivate a deactivated account (it logs in afresh)"
    )
    activate.add_argument("email")
    activate.set_defaults(handler=command_users_activate)
    set_role_parser = users_commands.add_parser(
        "set-role", help="give an account another role (never away from the last active admin)"
    )
    set_role_parser.add_argument("email")
    set_role_parser.add_argument("--role", required=True, choices=[role.value for role in Role])
    set_role_parser.set_defaults(handler=command_users_set_role)
    set_pw = users_commands.add_parser(
        "set-password", help="change an account's password and end its logins"
    )
    set_pw.add_argument("email")
    set_pw.add_argument(
        "--password-stdin",
        action="store_true",
        help=f"read the password from the first line of stdin (else {PASSWORD_ENV}, else ask)",
    )
    set_pw.set_defaults(handler=command_users_set_password)

    play_commands.add_commands(subparsers)
    job_commands.add_commands(subparsers)
    artifact_commands.add_commands(subparsers)
    study_commands.add_commands(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    args = build_parser().parse_args(argv)
    try:
        get_settings()
        return int(args.handler(args) or 0)
    except SettingsError as error:
        print(f"humanlike: {error}", file=sys.stderr)
        return 2
    except CommandError as error:
        print(f"humanlike: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
