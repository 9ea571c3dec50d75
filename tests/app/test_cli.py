"""The `humanlike` command line: help, migrate, users add, settings errors, and `run`."""

import argparse
import io
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import psutil
import pytest
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine

from app.cli import build_parser, ensure_first_admin, main, prepare
from app.db import alembic_config, make_engine, make_session_factory
from app.models import Role
from app.settings import Settings, get_settings
from app.web.security import authenticate
from tests.conftest import PROJECT_ROOT, SERVER_START_TIMEOUT_S, form_csrf_token, free_port

SUBCOMMANDS = ["run", "serve", "worker", "migrate", "users"]


def humanlike(
    *args: str, env: dict[str, str] | None = None, stdin: str | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        cwd=PROJECT_ROOT,
        env={**os.environ, **(env or {})},
        input=stdin,
        capture_output=True,
        text=True,
        timeout=60,
    )


HELP_COMMAND_LINE = re.compile(r"^    ([a-z][a-z-]*)\s{2,}\S", re.MULTILINE)


def help_commands(help_text: str) -> list[str]:
    """The commands the help describes, each on its own line (`    name   what it does`)."""
    return HELP_COMMAND_LINE.findall(help_text.partition("\ncommands:\n")[2])


def test_help_lists_every_subcommand() -> None:
    result = humanlike("--help")
    assert result.returncode == 0
    listed = help_commands(result.stdout)
    assert set(SUBCOMMANDS) <= set(listed), listed
    # Every command the parser knows has its own help line, and no line names an unknown one.
    (subparsers,) = (
        action
        for action in build_parser()._actions
        if isinstance(action, argparse._SubParsersAction)
    )
    assert listed == list(subparsers.choices)
    for command in SUBCOMMANDS:
        own = humanlike(command, "--help")
        assert own.returncode == 0 and own.stdout.startswith(f"usage: humanlike {command}")


def test_the_console_script_is_installed() -> None:
    script = Path(sys.executable).parent / "humanlike"
    result = subprocess.run([script, "users", "--help"], capture_output=True, text=True)
    assert result.returncode == 0
    assert "add" in result.stdout and "list" in result.stdout


def cli(monkeypatch: pytest.MonkeyPatch, *args: str, env: dict[str, str], stdin: str = "") -> int:
    """`humanlike ARGS` in this process (fast), with `env` set and `stdin` as standard input."""
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
    get_settings.cache_clear()
    return main(list(args))


def test_a_malformed_setting_stops_with_the_variable_named(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli(monkeypatch, "migrate", env={"HUMANLIKE_PORT": "eighty"}) == 2
    assert "HUMANLIKE_PORT" in capsys.readouterr().err


def test_migrate_brings_an_empty_database_to_head(
    db_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env = {"HUMANLIKE_DATABASE_URL": db_url, "HUMANLIKE_DATA_DIR": str(tmp_path)}
    assert cli(monkeypatch, "migrate", env=env) == 0
    head = ScriptDirectory.from_config(alembic_config(db_url)).get_current_head()
    engine = make_engine(db_url)
    try:
        with engine.connect() as connection:
            assert MigrationContext.configure(connection).get_current_revision() == head
    finally:
        engine.dispose()


def test_migrate_names_an_unreachable_database(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    url = f"postgresql+psycopg://nobody:secret@127.0.0.1:{free_port()}/nothing"
    assert cli(monkeypatch, "migrate", env={"HUMANLIKE_DATABASE_URL": url}) == 1
    err = capsys.readouterr().err
    assert "cannot reach the database" in err
    assert "secret" not in err


def test_users_add_with_password_on_stdin_or_in_the_environment(
    migrated_engine: Engine,
    db_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    env = {"HUMANLIKE_DATABASE_URL": db_url}
    added = cli(
        monkeypatch, "users", "add", "Lab@Example.org", "--role", "experimenter",
        "--password-stdin", env=env, stdin="correct horse battery\n",
    )  # fmt: skip
    assert added == 0
    from_env = cli(
        monkeypatch, "users", "add", "boss@example.org", "--role", "admin",
        env={**env, "HUMANLIKE_USER_PASSWORD": "staple of the lab"},
    )  # fmt: skip
    assert from_env == 0
    with make_session_factory(migrated_engine)() as session:
        lab = authenticate(session, "lab@example.org", "correct horse battery")
        boss = authenticate(session, "boss@example.org", "staple of the lab")
        assert lab is not None and lab.role == Role.EXPERIMENTER
        assert boss is not None and boss.role == Role.ADMIN
    capsys.readouterr()

    duplicate = cli(
        monkeypatch, "users", "add", "lab@example.org", "--role", "admin", "--password-stdin",
        env=env, stdin="another password\n",
    )  # fmt: skip
    assert duplicate == 1
    assert "already exists" in capsys.readouterr().err
    assert cli(monkeypatch, "users", "list", env=env) == 0
    listing = capsys.readouterr().out
    assert "lab@example.org\texperimenter\tactive" in listing
    assert "boss@example.org\tadmin\tactive" in listing


def test_users_add_refuses_without_a_password_or_with_a_bad_role(
    migrated_engine: Engine,
    db_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    env = {"HUMANLIKE_DATABASE_URL": db_url}
    assert cli(monkeypatch, "users", "add", "a@example.org", "--role", "admin", env=env) == 1
    assert "--password-stdin" in capsys.readouterr().err
    with pytest.raises(SystemExit) as bad_role:
        cli(monkeypatch, "users", "add", "a@example.org", "--role", "king", env=env)
    assert bad_role.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_the_first_admin_is_created_once(settings: Settings) -> None:
    generated = ensure_first_admin(settings)
    assert generated is not None and len(generated) >= 12
    assert ensure_first_admin(settings) is None
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            assert authenticate(session, settings.admin_email, generated) is not None
    finally:
        engine.dispose()


def test_the_first_admin_takes_the_configured_password(settings: Settings) -> None:
    configured = settings.model_copy(update={"admin_password": "from the environment"})
    assert ensure_first_admin(configured) is None
    engine = make_engine(settings.database_url)
    try:
        with make_session_factory(engine)() as session:
            assert authenticate(session, settings.admin_email, "from the environment")
    finally:
        engine.dispose()


@pytest.mark.parametrize(
    ("host", "secure", "warned"),
    [("0.0.0.0", False, True), ("192.0.2.7", False, True), ("0.0.0.0", True, False),
     ("127.0.0.1", False, False), ("localhost", False, False), ("::1", False, False)],
)  # fmt: skip
def test_a_server_start_warns_of_session_cookies_over_plain_http_beyond_this_machine(
    settings: Settings, capsys: pytest.CaptureFixture[str], host: str, secure: bool, warned: bool
) -> None:
    prepare(settings.model_copy(update={"host": host, "cookie_secure": secure}))
    err = capsys.readouterr().err
    assert ("HUMANLIKE_COOKIE_SECURE" in err) is warned, err
    if warned:
        assert f"HUMANLIKE_HOST={host}" in err and "HUMANLIKE_COOKIE_SECURE=true" in err


def wait_until_healthy(base_url: str, process: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while time.monotonic() < deadline:
        assert process.poll() is None, f"humanlike run exited with {process.returncode}"
        try:
            if httpx.get(f"{base_url}/healthz", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    pytest.fail(f"humanlike run did not answer /healthz within {SERVER_START_TIMEOUT_S} s")


def _printed_password(process: subprocess.Popen[str]) -> str:
    assert process.stdout is not None
    for line in process.stdout:
        if "first admin" in line:
            return line.split("password ")[1].split(" ")[0]
    pytest.fail("humanlike run printed no first admin password")


def test_run_serves_with_a_worker_and_ctrl_c_stops_both(tmp_path: Path) -> None:
    port = free_port()
    env = {
        **os.environ,
        "HUMANLIKE_DATA_DIR": str(tmp_path / "data"),
        "HUMANLIKE_PORT": str(port),
        "HUMANLIKE_ADMIN_EMAIL": "first@example.org",
    }
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "run"],
        cwd=PROJECT_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        base_url = f"http://127.0.0.1:{port}"
        wait_until_healthy(base_url, process)
        children = psutil.Process(process.pid).children()
        command_lines = [" ".join(child.cmdline()) for child in children]
        # The web child is uvicorn as app.web.server configures it (deflate off: see
        # tests/test_abuse_server.py).
        assert any("-m app.web.server" in line for line in command_lines)
        assert any("app.cli worker" in line for line in command_lines)
        assert (tmp_path / "data" / "humanlike.db").exists()
        assert (tmp_path / "data" / "artifacts").is_dir()

        password = _printed_password(process)
        with httpx.Client(base_url=base_url) as browser:
            token = form_csrf_token(browser.get("/login").text)
            form = {"email": "first@example.org", "password": password, "csrf_token": token}
            assert browser.post("/login", data=form).status_code == 303
            assert browser.get("/api/me").json()["role"] == "admin"

        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output
    assert not any(
        child.is_running() and child.status() != psutil.STATUS_ZOMBIE for child in children
    )
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{base_url}/healthz", timeout=1)

    assert password not in output  # printed once, in the line read above


def test_serve_is_the_web_service_alone_and_stops_on_sigterm(tmp_path: Path) -> None:
    port = free_port()
    env = {
        **os.environ,
        "HUMANLIKE_DATA_DIR": str(tmp_path / "data"),
        "HUMANLIKE_PORT": str(port),
        "HUMANLIKE_ADMIN_PASSWORD": "chosen by the operator",
    }
    process = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve"],
        cwd=PROJECT_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        wait_until_healthy(f"http://127.0.0.1:{port}", process)
        assert psutil.Process(process.pid).children() == []
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    # uvicorn shuts down gracefully, then re-raises the signal so the exit status tells of it.
    assert process.returncode in (0, -signal.SIGTERM), output
    assert "Application shutdown complete" in output
    assert "chosen by the operator" not in output
    engine = make_engine(f"sqlite:///{tmp_path / 'data' / 'humanlike.db'}")
    try:
        with make_session_factory(engine)() as session:
            assert authenticate(session, "admin@localhost", "chosen by the operator")
    finally:
        engine.dispose()
