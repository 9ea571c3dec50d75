"""What the job-kind tests share: a configured service on a migrated database, and `jobs run`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.engine import Engine

from app.cli import main
from app.settings import get_settings


@pytest.fixture
def configured(
    migrated_engine: Engine, db_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Engine:
    monkeypatch.setenv("HUMANLIKE_DATABASE_URL", db_url)
    monkeypatch.setenv("HUMANLIKE_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("HUMANLIKE_DEVICE", "cpu")
    get_settings.cache_clear()
    return migrated_engine


def jobs_run(capsys: pytest.CaptureFixture[str], kind: str, **params: Any) -> tuple[int, Any]:
    """`humanlike jobs run KIND --param k=v ...` (`a__b` for the dotted key `a.b`): the exit
    status and the last stdout line as JSON, or stderr when nothing reached stdout."""
    argv = ["jobs", "run", kind, "--no-progress"]
    for key, value in params.items():
        text = value if isinstance(value, str) else json.dumps(value)
        argv += ["--param", f"{key.replace('__', '.')}={text}"]
    status = main(argv)
    captured = capsys.readouterr()
    out = captured.out.strip().splitlines()
    return status, json.loads(out[-1]) if out else captured.err
