"""Trained policies in the artifact store: a `policies` row plus its file.

- `register_policy(session, settings, policy, name=..., ...)` writes an `agents.policy.Policy`
  to the artifact `policies/policy-{id}.pt` (`app.artifacts`: in the database on PostgreSQL,
  written in the session's transaction so the row and its bytes commit together; a file
  renamed into place in the directory store, so a reader never sees half a file) and adds its
  row: game, algorithm, α, teacher, job, and in `params` the file's temperature, demo episode
  ids, hyperparameters and code version.
- `import_policy(session, settings, file, name)` checks a policy file (`read_policy_metadata`)
  and stores it the same way; `export_policy(session, settings, id, out)` copies a stored
  policy out to a file.
- `policy_file(session, settings, row)`: a local file of the policy's bytes (the directory
  store's own file, or this host's cached copy of the database's), for `torch.load`.
- `record_evaluation(session, row, evaluation)` keeps the newest evaluation (an `evaluate` job's
  result) in `metrics["evaluation"]`.
- `policy_dict(row)` is what `GET /api/policies/{id}` answers (and `humanlike policies show
  --json`, which adds `file`, the local path on this machine): the policy by its `path` in the
  store, never where the store lies on the server.

The row's `path` is the artifact's name in the store.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy.orm import Session

from app.artifacts import ArtifactError, artifact_store
from app.artifacts.store import CHUNK_BYTES
from app.models import Policy as PolicyRow
from app.settings import Settings
from games import GAMES, no_such_game

if TYPE_CHECKING:
    from agents.policy import Policy

POLICIES_DIR = "policies"


class PolicyStoreError(ValueError):
    """A policy cannot be stored, found, imported or exported as asked."""


def policy_file(session: Session, settings: Settings, row: PolicyRow) -> Path:
    """A local file holding policy `row`'s bytes; `PolicyStoreError` when the store lacks it."""
    try:
        return artifact_store(settings, session).local_path(row.path)
    except ArtifactError as error:
        raise PolicyStoreError(f"policy {row.id}'s file is missing: {error}") from None


def _store_path(row_id: int) -> str:
    return f"{POLICIES_DIR}/policy-{row_id}.pt"


def _row_from_metadata(
    metadata: Mapping[str, Any],
    *,
    name: str,
    job_id: int | None,
    teacher_id: int | None,
    metrics: Mapping[str, Any] | None,
) -> PolicyRow:
    return PolicyRow(
        name=name,
        game=metadata["game"],
        algorithm=metadata["algorithm"],
        alpha=metadata.get("alpha"),
        teacher_id=teacher_id,
        job_id=job_id,
        path="",
        params={
            "temperature": metadata.get("temperature"),
            "demo_episode_ids": list(metadata.get("demo_episode_ids", [])),
            "hyperparameters": metadata.get("hyperparameters", {}),
            "env_id": metadata.get("env_id"),
            "observation_space": metadata.get("observation_space"),
            "code_version": metadata.get("code_version"),
        },
        metrics=dict(metrics or {}),
    )


def register_policy(
    session: Session,
    settings: Settings,
    policy: Policy,
    *,
    name: str,
    job_id: int | None = None,
    teacher_id: int | None = None,
    metrics: Mapping[str, Any] | None = None,
) -> PolicyRow:
    """Store a trained policy's file and add its row (the caller commits)."""
    from agents.policy import save_policy

    row = _row_from_metadata(
        policy.metadata, name=name, job_id=job_id, teacher_id=teacher_id, metrics=metrics
    )
    session.add(row)
    session.flush()
    row.path = _store_path(row.id)
    store = artifact_store(settings, session)
    with tempfile.TemporaryDirectory(dir=store.scratch_dir(), prefix=".saving-") as scratch:
        written = save_policy(policy, Path(scratch) / Path(row.path).name)
        store.put(row.path, written)
    session.flush()
    return row


def import_policy(session: Session, settings: Settings, file: Path, name: str) -> PolicyRow:
    """Copy a policy file into the store and add its row (the caller commits)."""
    from agents.policy import read_policy_metadata

    try:
        metadata = read_policy_metadata(file)
    except (OSError, ValueError) as error:
        raise PolicyStoreError(f"cannot import {file}: {error}") from None
    if metadata["game"] not in GAMES:
        raise PolicyStoreError(f"cannot import {file}: {no_such_game(metadata['game'])}")
    row = _row_from_metadata(metadata, name=name, job_id=None, teacher_id=None, metrics=None)
    session.add(row)
    session.flush()
    row.path = _store_path(row.id)
    artifact_store(settings, session).put(row.path, Path(file))
    session.flush()
    return row


def get_policy_row(session: Session, policy_id: int) -> PolicyRow:
    row = session.get(PolicyRow, policy_id)
    if row is None:
        raise PolicyStoreError(f"no policy with id {policy_id}")
    return row


def export_policy(session: Session, settings: Settings, policy_id: int, out: Path) -> Path:
    """Copy policy `policy_id`'s file to `out` (a temporary file renamed into place); the path
    written."""
    row = get_policy_row(session, policy_id)
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        source = artifact_store(settings, session).open(row.path)
    except ArtifactError:
        raise PolicyStoreError(f"policy {policy_id}'s file {row.path} is missing") from None
    handle, partial = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    try:
        with source, os.fdopen(handle, "wb") as file:
            shutil.copyfileobj(source, file, CHUNK_BYTES)
            file.flush()
            os.fsync(file.fileno())
        os.replace(partial, target)
    except BaseException:
        Path(partial).unlink(missing_ok=True)
        raise
    return target


def load_stored_policy(session: Session, settings: Settings, policy_id: int) -> Policy:
    """The policy `policy_id` ready to act (on the CPU)."""
    from agents.policy import load_policy

    row = get_policy_row(session, policy_id)
    return load_policy(policy_file(session, settings, row), game=row.game)


def record_evaluation(session: Session, row: PolicyRow, evaluation: Mapping[str, Any]) -> None:
    """Keep `evaluation` as the policy's newest (the caller commits)."""
    row.metrics = {**(row.metrics or {}), "evaluation": dict(evaluation)}
    session.flush()


def policy_dict(row: PolicyRow) -> dict[str, Any]:
    """A policy as `GET /api/policies/{id}` describes it (`path` relative to the store)."""
    params = row.params or {}
    metrics = row.metrics or {}
    return {
        "id": row.id,
        "name": row.name,
        "game": row.game,
        "algorithm": row.algorithm,
        "alpha": row.alpha,
        "temperature": params.get("temperature"),
        "teacher": row.teacher_id,
        "job": row.job_id,
        "path": row.path,
        "demo_episode_ids": params.get("demo_episode_ids", []),
        "evaluation": metrics.get("evaluation"),
        "metrics": {key: value for key, value in metrics.items() if key != "evaluation"},
        "hyperparameters": params.get("hyperparameters", {}),
        "code_version": params.get("code_version"),
        "created_at": row.created_at.isoformat() if row.created_at else None,
    }
