"""The database backend: artifacts in the `artifacts` and `artifact_chunks` tables, written
chunk by chunk in one transaction and read one chunk per query, with paths from the host's
read cache (`app.artifacts.cache.LocalCache`)."""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from sqlalchemy import Connection, Engine, delete, func, insert, select, update
from sqlalchemy.orm import Session

from app.artifacts.cache import LocalCache
from app.artifacts.store import (
    CHUNK_BYTES,
    ArtifactInfo,
    ArtifactMissing,
    ArtifactStore,
    check_name,
    copy_hashing,
    file_sha256,
)
from app.models import Artifact, ArtifactChunk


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
                        copy_hashing(source, out)
                    os.replace(partial, path)
                finally:
                    partial.unlink(missing_ok=True)
        return path

    def scratch_dir(self) -> Path:
        return self.cache.scratch()
