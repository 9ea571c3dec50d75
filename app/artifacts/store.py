"""The artifact store's interface (`ArtifactStore`), its names and errors, shared by both
backends (`app.artifacts.directory`, `app.artifacts.database`)."""

from __future__ import annotations

import contextlib
import hashlib
import re
import shutil
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

CHUNK_BYTES = 1024 * 1024
"""The bytes of one `artifact_chunks` row, and of every read and write of a stream."""
FIXED_MTIME = 0.0
"""The modification time every cached copy carries, so that a file served from the cache (by
nginx's `Last-Modified`) says nothing of when it was made or fetched; recency lives in atime."""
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


def copy_hashing(source: BinaryIO, target: BinaryIO) -> tuple[int, str]:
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
