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

import contextlib
import hashlib
import io
import os
import re
import shutil
import tempfile
import time
import uuid
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from sqlalchemy import Connection, Engine, delete, func, insert, select, update
from sqlalchemy.orm import Session

from app.models import Artifact, ArtifactChunk
from app.settings import Settings

CHUNK_BYTES = 1024 * 1024
"""The bytes of one `artifact_chunks` row, and of every read and write of a stream."""
FIXED_MTIME = 0.0
"""The modification time every cached copy carries, so that a file served from the cache (by
nginx's `Last-Modified`) says nothing of when it was made or fetched; recency lives in atime."""
RECENT_S = 60.0
"""A cached copy used within this many seconds is never evicted: its path may just have been
handed to a reader that has not opened it yet."""
_NAME = re.compile(r"[A-Za-z0-9_.=+-]+(?:/[A-Za-z0-9_.=+-]+)*")


class ArtifactError(ValueError):
    """An artifact name that is not one, or an artifact that cannot be stored or read."""


class ArtifactMissing(ArtifactError, FileNotFoundError):
    """No artifact of that name in the store."""


@dataclass(frozen=True)
class ArtifactInfo:
    name: str
    size: int
    sha256: str


def check_name(name: str) -> str:
    """`name` when it is a relative artifact name (`clips/abc.mp4`: parts of letters, digits
    and `_.=+-`, none `.` or `..`, none hidden), else `ArtifactError` naming it."""
    if (
        not isinstance(name, str)
        or _NAME.fullmatch(name) is None
        or any(part.startswith(".") for part in name.split("/"))
    ):
        raise ArtifactError(
            f"{name!r} is not an artifact name (relative, '/'-separated parts of letters, digits "
            "and _.=+-, none starting with '.')"
        )
    return name


def _copy_hashing(source: BinaryIO, target: BinaryIO) -> tuple[int, str]:
    digest = hashlib.sha256()
    size = 0
    for block in iter(lambda: source.read(CHUNK_BYTES), b""):
        digest.update(block)
        target.write(block)
        size += len(block)
    return size, digest.hexdigest()


def file_sha256(path: Path) -> str:
    """The hex SHA-256 of a file's bytes, read in `CHUNK_BYTES` blocks."""
    digest = hashlib.sha256()
    with path.open("rb") as file:
        for block in iter(lambda: file.read(CHUNK_BYTES), b""):
            digest.update(block)
    return digest.hexdigest()


class ArtifactStore(ABC):
    """Artifacts by relative name: put, open, exists, delete, list, size, and a local path."""

    @abstractmethod
    def put_stream(self, name: str, source: BinaryIO) -> ArtifactInfo:
        """Store `source`'s bytes (read to its end) as `name`, replacing any artifact of that
        name whole; its size and SHA-256."""

    def put(self, name: str, file: Path) -> ArtifactInfo:
        """Store the local file `file` as `name`."""
        with Path(file).open("rb") as source:
            return self.put_stream(name, source)

    @abstractmethod
    def open(self, name: str) -> BinaryIO:
        """The artifact's bytes as a stream to read (and close); `ArtifactMissing` without it."""

    @abstractmethod
    def info(self, name: str) -> ArtifactInfo | None:
        """The artifact's size and SHA-256, None without it."""

    def exists(self, name: str) -> bool:
        return self.info(name) is not None

    def size(self, name: str) -> int:
        found = self.info(name)
        if found is None:
            raise ArtifactMissing(f"no artifact {name!r} in the store")
        return found.size

    @abstractmethod
    def delete(self, name: str) -> None:
        """Remove `name` (nothing when there is none)."""

    @abstractmethod
    def list(self, prefix: str = "") -> list[str]:
        """The names that start with `prefix`, sorted."""

    @abstractmethod
    def local_path(self, name: str, sha256: str | None = None) -> Path:
        """A file on this host holding the artifact's bytes, for readers that need a path;
        `ArtifactMissing` without it. Read it, never write it. With the artifact's `sha256`
        (a clip's row has it) a cached copy is found without asking the database."""

    @property
    @abstractmethod
    def served_root(self) -> Path:
        """The folder every `local_path` lies under (what a proxy's internal location serves)."""

    @abstractmethod
    def working_copy(self, name: str) -> Path:
        """A local file a writer keeps `name` in between saves (a training's checkpoint),
        holding the stored bytes when there are any; `save_working_copy` stores it again."""

    def save_working_copy(self, name: str, path: Path) -> None:
        """Store the working copy `path` of `name` (after each save)."""
        self.put(name, path)

    @contextlib.contextmanager
    def staging(self, prefix: str) -> Iterator[Path]:
        """A local folder to write files into; when the block ends without error every file
        under it is stored as `prefix/<its relative path>`. Nothing is stored on an error."""
        check_name(prefix)
        scratch = Path(tempfile.mkdtemp(prefix=".staging-", dir=self.scratch_dir()))
        try:
            yield scratch
            for path in sorted(scratch.rglob("*")):
                if path.is_file():
                    self._take(f"{prefix}/{path.relative_to(scratch).as_posix()}", path)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)

    def _take(self, name: str, file: Path) -> None:
        """Store the scratch file `file` as `name` (it may be moved away)."""
        self.put(name, file)

    @abstractmethod
    def scratch_dir(self) -> Path:
        """A local folder on the same file system as the store's files (or cache)."""


class DirectoryStore(ArtifactStore):
    """Artifacts as files under `root` (`HUMANLIKE_ARTIFACTS_DIR`). A file stored by `put`
    carries `FIXED_MTIME`, as cached copies do, so that nginx serving it says nothing of when
    it was made."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _path(self, name: str) -> Path:
        return self.root / check_name(name)

    def put_stream(self, name: str, source: BinaryIO) -> ArtifactInfo:
        target = self._path(name)
        target.parent.mkdir(parents=True, exist_ok=True)
        handle, partial = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
        try:
            with os.fdopen(handle, "wb") as out:
                size, sha = _copy_hashing(source, out)
                out.flush()
                os.fsync(out.fileno())
            os.utime(partial, (time.time(), FIXED_MTIME))
            os.replace(partial, target)
        except BaseException:
            Path(partial).unlink(missing_ok=True)
            raise
        return ArtifactInfo(name, size, sha)

    def open(self, name: str) -> BinaryIO:
        try:
            return self._path(name).open("rb")
        except (FileNotFoundError, IsADirectoryError):
            raise ArtifactMissing(f"no artifact {name!r} in {self.root}") from None

    def info(self, name: str) -> ArtifactInfo | None:
        path = self._path(name)
        if not path.is_file():
            return None
        return ArtifactInfo(name, path.stat().st_size, file_sha256(path))

    def exists(self, name: str) -> bool:
        return self._path(name).is_file()

    def size(self, name: str) -> int:
        try:
            return self._path(name).stat().st_size
        except FileNotFoundError:
            raise ArtifactMissing(f"no artifact {name!r} in {self.root}") from None

    def delete(self, name: str) -> None:
        self._path(name).unlink(missing_ok=True)

    def list(self, prefix: str = "") -> list[str]:
        if not self.root.is_dir():
            return []
        names = (
            path.relative_to(self.root).as_posix()
            for path in self.root.rglob("*")
            if path.is_file()
        )
        return sorted(
            name
            for name in names
            if name.startswith(prefix) and not any(p.startswith(".") for p in name.split("/"))
        )

    def local_path(self, name: str, sha256: str | None = None) -> Path:
        path = self._path(name)
        if not path.is_file():
            raise ArtifactMissing(f"no artifact {name!r} in {self.root}")
        return path

    @property
    def served_root(self) -> Path:
        return self.root

    def working_copy(self, name: str) -> Path:
        path = self._path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def save_working_copy(self, name: str, path: Path) -> None:
        if Path(path).resolve() != self._path(name).resolve():
            self.put(name, path)

    def _take(self, name: str, file: Path) -> None:
        target = self._path(name)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(file, target)

    def scratch_dir(self) -> Path:
        self.root.mkdir(parents=True, exist_ok=True)
        return self.root


class LocalCache:
    """This host's copies of database artifacts: `root/objects/{sha256}`, at most `max_bytes`
    together. A copy is filled once (streamed to a temporary file, checked against its SHA-256,
    renamed into place) and found again by its hash, so a replaced artifact (a checkpoint saved
    again) never reads a stale copy. Each use stamps the copy's atime; after each fill the
    least recently used copies go until the total fits, except those used in the last
    `RECENT_S`. Several processes of one host share it: every step is a rename or an unlink."""

    def __init__(self, root: Path, max_bytes: int) -> None:
        self.root = Path(root)
        self.max_bytes = max_bytes

    @property
    def objects(self) -> Path:
        return self.root / "objects"

    def path_of(self, sha256: str) -> Path:
        return self.objects / sha256

    def scratch(self) -> Path:
        self.objects.mkdir(parents=True, exist_ok=True)
        return self.root

    def find(self, sha256: str) -> Path | None:
        path = self.path_of(sha256)
        try:
            os.utime(path, (time.time(), FIXED_MTIME))
        except FileNotFoundError:
            return None
        return path

    def fill(self, sha256: str, source: BinaryIO) -> Path:
        """Copy `source` in as the copy of `sha256`; `ArtifactError` when its bytes differ."""
        target = self.path_of(sha256)
        self.scratch()
        handle, partial = tempfile.mkstemp(dir=self.root, prefix=".filling-")
        try:
            with os.fdopen(handle, "wb") as out:
                _, got = _copy_hashing(source, out)
            if got != sha256:
                raise ArtifactError(f"the artifact read back has SHA-256 {got}, not {sha256}")
            os.utime(partial, (time.time(), FIXED_MTIME))
            os.replace(partial, target)
        finally:
            Path(partial).unlink(missing_ok=True)
        self.evict()
        return target

    def adopt(self, sha256: str, file: Path) -> Path:
        """Keep the local file `file` (whose hash is `sha256`) as its copy, by a hard link
        where the file system allows, else a copy."""
        target = self.path_of(sha256)
        if self.find(sha256) is not None:
            return target
        self.scratch()
        partial = self.root / f".adopting-{uuid.uuid4().hex}"
        try:
            try:
                os.link(file, partial)
            except OSError:
                shutil.copyfile(file, partial)
            os.utime(partial, (time.time(), FIXED_MTIME))
            os.replace(partial, target)
        finally:
            partial.unlink(missing_ok=True)
        self.evict()
        return target

    def total_bytes(self) -> int:
        return sum(entry.stat().st_size for entry in self._entries())

    def _entries(self) -> list[os.DirEntry[str]]:
        try:
            with os.scandir(self.objects) as entries:
                return [entry for entry in entries if entry.is_file()]
        except FileNotFoundError:
            return []

    def evict(self) -> None:
        """Drop least recently used copies until the total is at most `max_bytes`."""
        entries = [(entry.stat(), entry.path) for entry in self._entries()]
        total = sum(stat.st_size for stat, _ in entries)
        recent = time.time() - RECENT_S
        for stat, path in sorted(entries, key=lambda item: item[0].st_atime):
            if total <= self.max_bytes:
                return
            if stat.st_atime >= recent:
                continue
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            total -= stat.st_size


class _ChunkReader(io.RawIOBase):
    """An artifact's chunks read one query at a time, in order."""

    def __init__(self, engine: Engine, artifact_id: int, name: str, size: int) -> None:
        self._engine = engine
        self._id = artifact_id
        self._name = name
        self._left = size
        self._index = 0
        self._buffer = b""

    def readable(self) -> bool:
        return True

    def readinto(self, target: memoryview) -> int:  # type: ignore[override]
        if not self._buffer:
            if self._left <= 0:
                return 0
            with self._engine.connect() as connection:
                data = connection.scalar(
                    select(ArtifactChunk.data).where(
                        ArtifactChunk.artifact_id == self._id, ArtifactChunk.seq == self._index
                    )
                )
            if data is None:
                raise ArtifactMissing(
                    f"artifact {self._name!r} was replaced or deleted while it was read"
                )
            self._buffer = bytes(data)
            self._index += 1
            self._left -= len(self._buffer)
        count = min(len(target), len(self._buffer))
        target[:count] = self._buffer[:count]
        self._buffer = self._buffer[count:]
        return count


def _delete_named(connection: Connection, name: str) -> None:
    """Delete the artifact `name` and its chunks (explicitly: a SQLite connection may not
    enforce the cascade)."""
    found = select(Artifact.id).where(Artifact.name == name).scalar_subquery()
    connection.execute(delete(ArtifactChunk).where(ArtifactChunk.artifact_id == found))
    connection.execute(delete(Artifact).where(Artifact.name == name))


class DatabaseStore(ArtifactStore):
    """Artifacts in the `artifacts` and `artifact_chunks` tables of `engine`'s database, read
    through this host's `cache` where a path is needed."""

    def __init__(self, engine: Engine, cache: LocalCache, session: Session | None = None) -> None:
        self.engine = engine
        self.cache = cache
        self.session = session

    @contextlib.contextmanager
    def _writing(self) -> Iterator[Connection]:
        """The connection writes go through: the session's (its caller commits them with its
        own rows), else a transaction of their own."""
        if self.session is not None:
            yield self.session.connection()
            return
        with self.engine.begin() as connection:
            yield connection

    def put_stream(self, name: str, source: BinaryIO) -> ArtifactInfo:
        check_name(name)
        digest = hashlib.sha256()
        size = 0
        with self._writing() as connection:
            _delete_named(connection, name)
            artifact_id = connection.scalar(
                insert(Artifact).values(name=name, size=0, sha256="").returning(Artifact.id)
            )
            index = 0
            for block in iter(lambda: source.read(CHUNK_BYTES), b""):
                digest.update(block)
                size += len(block)
                connection.execute(
                    insert(ArtifactChunk).values(artifact_id=artifact_id, seq=index, data=block)
                )
                index += 1
            sha = digest.hexdigest()
            connection.execute(
                update(Artifact).where(Artifact.id == artifact_id).values(size=size, sha256=sha)
            )
        return ArtifactInfo(name, size, sha)

    def put(self, name: str, file: Path) -> ArtifactInfo:
        stored = super().put(name, file)
        self.cache.adopt(stored.sha256, Path(file))
        return stored

    def _row(self, name: str) -> tuple[int, int, str] | None:
        with self.engine.connect() as connection:
            row = connection.execute(
                select(Artifact.id, Artifact.size, Artifact.sha256).where(
                    Artifact.name == check_name(name)
                )
            ).first()
        return None if row is None else (row[0], row[1], row[2])

    def open(self, name: str) -> BinaryIO:
        row = self._row(name)
        if row is None:
            raise ArtifactMissing(f"no artifact {name!r} in the database")
        cached = self.cache.find(row[2])
        if cached is not None:
            return cached.open("rb")
        return io.BufferedReader(_ChunkReader(self.engine, row[0], name, row[1]), CHUNK_BYTES)

    def info(self, name: str) -> ArtifactInfo | None:
        row = self._row(name)
        return None if row is None else ArtifactInfo(name, row[1], row[2])

    def delete(self, name: str) -> None:
        """Remove `name`, and its working copy on this host if there is one."""
        with self._writing() as connection:
            _delete_named(connection, check_name(name))
        (self.cache.root / "work" / name).unlink(missing_ok=True)

    def list(self, prefix: str = "") -> list[str]:
        with self.engine.connect() as connection:
            names = connection.scalars(
                select(Artifact.name)
                .where(func.substr(Artifact.name, 1, len(prefix)) == prefix)
                .order_by(Artifact.name)
            )
            return list(names)

    def local_path(self, name: str, sha256: str | None = None) -> Path:
        if sha256:
            known = self.cache.find(sha256)
            if known is not None:
                return known
        row = self._row(name)
        if row is None:
            raise ArtifactMissing(f"no artifact {name!r} in the database")
        artifact_id, size, sha = row
        cached = self.cache.find(sha)
        if cached is not None:
            return cached
        reader = io.BufferedReader(_ChunkReader(self.engine, artifact_id, name, size), CHUNK_BYTES)
        with reader:
            return self.cache.fill(sha, reader)

    @property
    def served_root(self) -> Path:
        return self.cache.objects

    def working_copy(self, name: str) -> Path:
        path = self.cache.root / "work" / check_name(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        stored = self.info(name)
        if stored is None:
            path.unlink(missing_ok=True)
        elif not path.is_file() or file_sha256(path) != stored.sha256:
            with self.open(name) as source:
                partial = path.with_name(f".{path.name}.{uuid.uuid4().hex}")
                try:
                    with partial.open("wb") as out:
                        _copy_hashing(source, out)
                    os.replace(partial, path)
                finally:
                    partial.unlink(missing_ok=True)
        return path

    def scratch_dir(self) -> Path:
        return self.cache.scratch()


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
