"""The directory backend: artifacts as files under one folder (`HUMANLIKE_ARTIFACTS_DIR`)."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import BinaryIO

from app.artifacts.store import (
    FIXED_MTIME,
    ArtifactInfo,
    ArtifactMissing,
    ArtifactStore,
    check_name,
    copy_hashing,
    file_sha256,
)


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
                size, sha = copy_hashing(source, out)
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
