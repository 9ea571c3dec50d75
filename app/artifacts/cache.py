"""The per-host read cache of database artifacts (`HUMANLIKE_ARTIFACT_CACHE_DIR`): content-addressed
copies, bounded, least recently used evicted first."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
import uuid
from pathlib import Path
from typing import BinaryIO

from app.artifacts.store import (
    FIXED_MTIME,
    ArtifactError,
    copy_hashing,
)

RECENT_S = 60.0
"""A cached copy used within this many seconds is never evicted: its path may just have been
handed to a reader that has not opened it yet."""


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
                _, got = copy_hashing(source, out)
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
