"""Tests' access to the artifact store the settings configure (`app.artifacts`): a stored
artifact as a local file, or put from bytes, as the service itself reads and writes them."""

from __future__ import annotations

import io
from pathlib import Path

from app.artifacts import artifact_store
from app.db import make_engine
from app.settings import Settings


def stored_path(settings: Settings, name: str) -> Path:
    """A local file of the stored artifact `name` (the store's own file, or the cached copy)."""
    engine = make_engine(settings.database_url)
    try:
        return artifact_store(settings, engine).local_path(name)
    finally:
        engine.dispose()


def store_bytes(settings: Settings, name: str, data: bytes) -> str:
    """Store `data` as the artifact `name`; its SHA-256."""
    engine = make_engine(settings.database_url)
    try:
        return artifact_store(settings, engine).put_stream(name, io.BytesIO(data)).sha256
    finally:
        engine.dispose()


def is_stored(settings: Settings, name: str) -> bool:
    """Whether the store `settings` configure holds the artifact `name`."""
    engine = make_engine(settings.database_url)
    try:
        return artifact_store(settings, engine).exists(name)
    finally:
        engine.dispose()
