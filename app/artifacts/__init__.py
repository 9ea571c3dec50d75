"""The artifact store: every file the service makes (policies, checkpoints, clips, exports, sweep
CSVs and plots, judge results) goes through one interface, `ArtifactStore`, under a relative
name such as `policies/policy-7.pt` or `clips/{token}.mp4` (the `path` the database rows keep).

Two backends, chosen by `HUMANLIKE_ARTIFACT_STORE` (`auto`: `database` on PostgreSQL,
`directory` on SQLite, so `make run` keeps its files under `DATA_DIR/artifacts`):

- `DirectoryStore`: files under `HUMANLIKE_ARTIFACTS_DIR`, written to a temporary file and
  renamed into place (a reader never sees half a file). Shared past one host only through a
  volume every host mounts.
- `DatabaseStore`: artifacts in the database itself, so a host that has the database URL has
  every artifact. An `artifacts` row (name, size, SHA-256, created_at) and its bytes in
  `artifact_chunks` rows of `CHUNK_BYTES`, keyed by (artifact id, index). Written chunk by
  chunk in one transaction (readers see the old artifact until it commits, and a replaced name
  never shows half a file), read one chunk per query: no artifact is ever held whole in memory.

What a reader needs a path for (torch.load of a policy, PyAV, a file handed to nginx or sent as
a file) comes from `local_path(name)`: the directory store's own file, or the database store's
copy in the host's read cache (`LocalCache`, `HUMANLIKE_ARTIFACT_CACHE_DIR`): content-addressed
by SHA-256, bounded to `HUMANLIKE_ARTIFACT_CACHE_BYTES`, least recently used evicted first.
What a writer makes as files (a policy file, an export folder, a sweep's CSV and plot) it
writes into `staging(prefix)`, a local folder whose files become artifacts under `prefix` when
the block ends.

`artifact_store(settings, engine)` is the one way to get the configured store. `agents/` never
sees it: it is handed paths and callbacks (`agents.training.Checkpoint(on_save=...)`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import Engine
from sqlalchemy.orm import Session

from app.artifacts.cache import LocalCache
from app.artifacts.database import DatabaseStore
from app.artifacts.directory import DirectoryStore
from app.artifacts.store import ArtifactError, ArtifactStore
from app.settings import Settings

__all__ = [
    "ArtifactError",
    "ArtifactStore",
    "DatabaseStore",
    "DirectoryStore",
    "LocalCache",
    "MigrationReport",
    "artifact_store",
    "migrate_directory",
    "served_root",
]


def artifact_store(settings: Settings, bind: Engine | Session) -> ArtifactStore:
    """The store `settings` configure (`HUMANLIKE_ARTIFACT_STORE`) over the database of `bind`:
    an engine (each write its own transaction), or a session (writes in its transaction, so an
    artifact and the row that names it commit together)."""
    if settings.artifact_backend == "database":
        cache = LocalCache(settings.artifact_cache_dir, settings.artifact_cache_bytes)
        if isinstance(bind, Session):
            engine = bind.get_bind()
            assert isinstance(engine, Engine)
            return DatabaseStore(engine, cache, bind)
        return DatabaseStore(bind, cache)
    return DirectoryStore(settings.artifacts_dir)


def served_root(settings: Settings) -> Path:
    """The folder on this host under which the configured store's `local_path`s lie: the
    directory store's folder, or the read cache's copies (`ArtifactStore.served_root`)."""
    if settings.artifact_backend == "database":
        return LocalCache(settings.artifact_cache_dir, settings.artifact_cache_bytes).objects
    return settings.artifacts_dir


@dataclass(frozen=True)
class MigrationReport:
    copied: list[str]
    unchanged: list[str]


def migrate_directory(source: DirectoryStore, target: ArtifactStore) -> MigrationReport:
    """Copy every artifact of the directory store `source` into `target`, checked: an artifact
    `target` already holds with the same SHA-256 is left alone (so running it again copies
    nothing), any other is stored and read back to compare its hash. `ArtifactError` names the
    first artifact whose copy does not match; the files of `source` are never changed."""
    copied: list[str] = []
    unchanged: list[str] = []
    for name in source.list():
        want = source.info(name)
        if want is None:  # removed meanwhile
            continue
        have = target.info(name)
        if have is not None and have.sha256 == want.sha256 and have.size == want.size:
            unchanged.append(name)
            continue
        stored = target.put(name, source.local_path(name))
        check = target.info(name)
        if stored.sha256 != want.sha256 or check is None or check.sha256 != want.sha256:
            raise ArtifactError(
                f"{name}: the copy's SHA-256 differs from the file's ({want.sha256}); "
                "it changed while being copied, or the database store is damaged"
            )
        copied.append(name)
    return MigrationReport(copied, unchanged)
