"""The artifact store (`app.artifacts`), on SQLite and on PostgreSQL: a large artifact written
and read back in chunks, never held whole; names that are not names refused; a replaced
artifact's old chunks gone; the read cache's bound and its hash check; `humanlike artifacts
migrate` copying a directory into the database, checksummed and idempotent; a policy trained by
a worker on one host (its own data directory) loaded, downloaded and played by a web process on
another (an empty data directory, the same database); a clip stored on one host served by the
other, whole, in ranges and through `X-Accel-Redirect`, with the same 404 for who may not."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, func, select, update

from app.artifacts import (
    ArtifactError,
    ArtifactStore,
    DatabaseStore,
    DirectoryStore,
    LocalCache,
    artifact_store,
)
from app.artifacts.cache import RECENT_S
from app.artifacts.store import CHUNK_BYTES, FIXED_MTIME, ArtifactMissing
from app.cli import main
from app.db import make_session_factory
from app.jobs.submit import run_job_in_process, submit_job
from app.models import Artifact, ArtifactChunk, Clip, JobStatus, Policy
from app.policies import load_stored_policy
from app.settings import Settings, get_settings, load_settings
from app.tasks import KINDS
from app.web.main import create_app
from app.web.proxy import ACCEL_LOCATION
from app.web.routes.recordings import load_policy_actor
from games import GAMES
from tests.conftest import TEST_SECRET_KEY, Account, log_in

LARGE = 24 * CHUNK_BYTES + 12345
"""A 24 MiB artifact: held whole (even once) it would pass `MEMORY_BOUND` four times over."""
MEMORY_BOUND = 6 * CHUNK_BYTES
"""A few chunks' worth: the chunk in hand and the copies the driver makes of it."""


class Generated(io.RawIOBase):
    """`size` deterministic bytes, made as they are read (never all in memory)."""

    def __init__(self, size: int) -> None:
        self.left = size
        self.counter = 0
        self.digest = hashlib.sha256()

    def readable(self) -> bool:
        return True

    def readinto(self, target: Any) -> int:
        count = min(len(target), self.left, 64 * 1024)
        block = b""
        while len(block) < count:
            block += hashlib.sha256(self.counter.to_bytes(8, "big")).digest() * 64
            self.counter += 1
        block = block[:count]
        target[:count] = block
        self.digest.update(block)
        self.left -= count
        return count


def database_store(engine: Engine, root: Path, max_bytes: int = 1 << 30) -> DatabaseStore:
    return DatabaseStore(engine, LocalCache(root, max_bytes))


@pytest.fixture(params=["database", "directory"])
def store(request: pytest.FixtureRequest, migrated_engine: Engine, tmp_path: Path) -> ArtifactStore:
    if request.param == "database":
        return database_store(migrated_engine, tmp_path / "cache")
    return DirectoryStore(tmp_path / "artifacts")


def test_a_large_artifact_round_trips_in_chunks_without_being_held_whole(
    migrated_engine: Engine, tmp_path: Path
) -> None:
    store = database_store(migrated_engine, tmp_path / "cache")
    source = Generated(LARGE)
    tracemalloc.start()
    try:
        stored = store.put_stream("exports/job-1/large.npz", io.BufferedReader(source))
        _, put_peak = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        digest = hashlib.sha256()
        read = 0
        with store.open("exports/job-1/large.npz") as stream:
            for block in iter(lambda: stream.read(100_000), b""):
                digest.update(block)
                read += len(block)
        _, read_peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert (stored.size, stored.sha256) == (LARGE, source.digest.hexdigest())
    assert (read, digest.hexdigest()) == (LARGE, stored.sha256)
    assert put_peak < MEMORY_BOUND, f"writing held {put_peak} bytes at once"
    assert read_peak < MEMORY_BOUND, f"reading held {read_peak} bytes at once"
    with migrated_engine.connect() as connection:
        sizes = connection.execute(
            select(func.length(ArtifactChunk.data)).order_by(ArtifactChunk.seq)
        ).scalars()
        assert list(sizes) == [CHUNK_BYTES] * 24 + [12345]
        row = connection.execute(select(Artifact.size, Artifact.sha256)).one()
        assert tuple(row) == (LARGE, stored.sha256)
    # A path for readers that need one: this host's copy, checked against the hash.
    other_host = database_store(migrated_engine, tmp_path / "other-cache")
    path = other_host.local_path("exports/job-1/large.npz")
    assert path.parent == other_host.served_root
    assert path.stat().st_size == LARGE and path.name == stored.sha256
    assert path.stat().st_mtime == FIXED_MTIME


@pytest.mark.parametrize(
    "name", ["", "/etc/passwd", "../secret_key", "clips/../../x", "clips/.hidden", "a//b", "a b"]
)
def test_names_that_are_not_artifact_names_are_refused(store: ArtifactStore, name: str) -> None:
    with pytest.raises(ArtifactError, match="is not an artifact name"):
        store.put_stream(name, io.BytesIO(b"x"))
    with pytest.raises(ArtifactError, match="is not an artifact name"):
        store.local_path(name)


def test_put_open_exists_size_list_and_delete(store: ArtifactStore) -> None:
    for name, data in [("sweeps/job-2/a.csv", b"a,b\n"), ("sweeps/job-2/a.png", b"png"),
                       ("sweeps/job-20/b.csv", b"b"), ("clips/t.mp4", b"mp4")]:  # fmt: skip
        store.put_stream(name, io.BytesIO(data))
    assert store.list("sweeps/job-2/") == ["sweeps/job-2/a.csv", "sweeps/job-2/a.png"]
    assert store.list() == sorted(
        ["clips/t.mp4", "sweeps/job-2/a.csv", "sweeps/job-2/a.png", "sweeps/job-20/b.csv"]
    )
    assert store.exists("clips/t.mp4") and store.size("sweeps/job-2/a.csv") == 4
    with store.open("sweeps/job-2/a.csv") as stream:
        assert stream.read() == b"a,b\n"
    store.put_stream("sweeps/job-2/a.csv", io.BytesIO(b"replaced"))
    assert store.local_path("sweeps/job-2/a.csv").read_bytes() == b"replaced"
    store.delete("sweeps/job-2/a.csv")
    store.delete("sweeps/job-2/a.csv")  # nothing to delete: no error
    assert not store.exists("sweeps/job-2/a.csv") and store.info("sweeps/job-2/a.csv") is None
    with pytest.raises(ArtifactMissing):
        store.open("sweeps/job-2/a.csv")
    with pytest.raises(ArtifactMissing):
        store.size("sweeps/job-2/a.csv")
    with store.staging("exports/job-3") as folder:
        (folder / "minari" / "data").mkdir(parents=True)
        (folder / "minari" / "data" / "main_data.hdf5").write_bytes(b"h5")
        (folder / "apple.npz").write_bytes(b"npz")
    assert store.list("exports/job-3") == [
        "exports/job-3/apple.npz",
        "exports/job-3/minari/data/main_data.hdf5",
    ]
    with pytest.raises(RuntimeError), store.staging("exports/job-4") as folder:
        (folder / "half.npz").write_bytes(b"half")
        raise RuntimeError("the export failed")
    assert store.list("exports/job-4") == []


def test_a_replaced_artifact_keeps_no_chunk_of_the_old_one(
    migrated_engine: Engine, tmp_path: Path
) -> None:
    store = database_store(migrated_engine, tmp_path / "cache")
    store.put_stream("checkpoints/job-1.ckpt", io.BufferedReader(Generated(3 * CHUNK_BYTES)))
    store.put_stream("checkpoints/job-1.ckpt", io.BytesIO(b"newer"))
    with migrated_engine.connect() as connection:
        assert connection.scalar(select(func.count()).select_from(ArtifactChunk)) == 1
        assert connection.scalar(select(func.count()).select_from(Artifact)) == 1
    assert store.local_path("checkpoints/job-1.ckpt").read_bytes() == b"newer"
    store.delete("checkpoints/job-1.ckpt")
    with migrated_engine.connect() as connection:
        assert connection.scalar(select(func.count()).select_from(ArtifactChunk)) == 0


def test_the_cache_keeps_its_bound_the_least_recently_used_going_first(
    migrated_engine: Engine, tmp_path: Path
) -> None:
    writer = database_store(migrated_engine, tmp_path / "writer-cache")
    names = [f"policies/policy-{k}.pt" for k in range(5)]
    for k, name in enumerate(names):
        writer.put_stream(name, io.BytesIO(bytes([k]) * CHUNK_BYTES))
    reader = database_store(migrated_engine, tmp_path / "cache", max_bytes=3 * CHUNK_BYTES)
    now = time.time()
    paths = []
    for k, name in enumerate(names):
        path = reader.local_path(name)
        # Used long ago, the older names first: each may go to make room.
        os.utime(path, (now - 10 * RECENT_S + k, FIXED_MTIME))
        paths.append(path)
    kept = sorted(path.name for path in reader.served_root.iterdir())
    assert reader.cache.total_bytes() <= 3 * CHUNK_BYTES
    assert kept == sorted(path.name for path in paths[2:])
    # A copy used just now is kept even past the bound: its reader may not have opened it yet.
    for path in paths[2:]:
        os.utime(path, (now, FIXED_MTIME))
    reader.local_path(names[0])
    assert reader.cache.total_bytes() == 4 * CHUNK_BYTES
    # A used copy is found by its hash again; one evicted is fetched again, whole.
    assert reader.local_path(names[4]).read_bytes() == bytes([4]) * CHUNK_BYTES
    os.utime(paths[0], (now - 10 * RECENT_S, FIXED_MTIME))
    for path in paths[2:]:
        os.utime(path, (now - 5 * RECENT_S, FIXED_MTIME))
    reader.cache.evict()
    assert reader.cache.total_bytes() <= 3 * CHUNK_BYTES and not paths[0].exists()
    assert reader.local_path(names[0]).read_bytes() == bytes([0]) * CHUNK_BYTES


def test_a_copy_whose_bytes_do_not_match_the_stored_hash_is_refused(
    migrated_engine: Engine, tmp_path: Path
) -> None:
    store = database_store(migrated_engine, tmp_path / "cache")
    store.put_stream("clips/t.mp4", io.BytesIO(b"the clip"))
    with migrated_engine.begin() as connection:
        connection.execute(update(ArtifactChunk).values(data=b"tampered"))
    with pytest.raises(ArtifactError, match="SHA-256"):
        database_store(migrated_engine, tmp_path / "other").local_path("clips/t.mp4")
    assert list((tmp_path / "other" / "objects").iterdir()) == []


@pytest.fixture
def database_settings(configured: Engine, monkeypatch: pytest.MonkeyPatch) -> Settings:
    """The CLI's settings (`configured`) with the database store, on SQLite too."""
    monkeypatch.setenv("HUMANLIKE_ARTIFACT_STORE", "database")
    get_settings.cache_clear()
    return get_settings()


def test_migrate_copies_a_directory_into_the_database_checksummed_and_once(
    database_settings: Settings, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    root = database_settings.artifacts_dir
    files = {
        "policies/policy-1.pt": os.urandom(3 * CHUNK_BYTES // 2),
        "clips/abc.mp4": b"mp4 bytes",
        "sweeps/job-4/apple-alpha-sweep.csv": b"alpha\n",
    }
    for name, data in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(data)

    def migrate() -> dict[str, Any]:
        assert main(["artifacts", "migrate"]) == 0
        return dict(json.loads(capsys.readouterr().out))

    first = migrate()
    assert (first["copied"], first["unchanged"], first["to"]) == (3, 0, "database")
    again = migrate()
    assert (again["copied"], again["unchanged"]) == (0, 3)
    (root / "clips" / "abc.mp4").write_bytes(b"changed since")
    assert migrate()["names"] == ["clips/abc.mp4"]
    files["clips/abc.mp4"] = b"changed since"
    # Another host (another, empty data directory) reads them all from the database.
    elsewhere = database_settings.model_copy(
        update={
            "data_dir": tmp_path / "b",
            "artifact_cache_dir": tmp_path / "b" / "cache",
            "artifacts_dir": tmp_path / "b" / "artifacts",
        }  # fmt: skip
    )
    with make_session_factory(database_engine(database_settings))() as session:
        store = artifact_store(elsewhere, session)
        assert store.list() == sorted(files)
        for name, data in files.items():
            assert store.local_path(name).read_bytes() == data
            assert store.info(name).sha256 == hashlib.sha256(data).hexdigest()  # type: ignore[union-attr]
    assert all((root / name).read_bytes() == data for name, data in files.items())
    assert main(["artifacts", "migrate", "--from", str(tmp_path / "none")]) == 1
    assert "is not a directory of artifacts" in capsys.readouterr().err


def database_engine(settings: Settings) -> Engine:
    from app.db import make_engine

    return make_engine(settings.database_url)


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_migrate_refuses_to_copy_the_directory_store_into_itself(
    configured: Engine, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HUMANLIKE_ARTIFACT_STORE", "directory")
    get_settings.cache_clear()
    get_settings().artifacts_dir.mkdir(parents=True, exist_ok=True)
    assert main(["artifacts", "migrate"]) == 1
    assert "HUMANLIKE_ARTIFACT_STORE=database" in capsys.readouterr().err


def host_settings(db_url: str, data_dir: Path, **overrides: Any) -> Settings:
    """One host's settings: its own data directory, the shared database, the database store
    (PostgreSQL's default; chosen on SQLite)."""
    return load_settings(
        data_dir=data_dir,
        database_url=db_url,
        secret_key=TEST_SECRET_KEY,
        device="cpu",
        artifact_store="database",
        **overrides,
    )


@pytest.mark.usefixtures("one_torch_thread")
def test_a_policy_trained_on_one_host_plays_on_another_with_an_empty_data_directory(
    migrated_engine: Engine, db_url: str, tmp_path: Path, admin_user: Account
) -> None:
    worker_host = host_settings(db_url, tmp_path / "worker-host")
    web_host = host_settings(db_url, tmp_path / "web-host")
    if not db_url.startswith("sqlite"):
        assert load_settings(database_url=db_url).artifact_backend == "database"
    sessions = make_session_factory(migrated_engine)
    with sessions() as session:
        recording = submit_job(session, KINDS, "record_demos", {"bot": "humanlike", "episodes": 2})
        session.commit()
    assert run_job_in_process(
        worker_host, KINDS, recording.id, session_factory=sessions
    ).status == (JobStatus.SUCCEEDED)
    params = {"game": "apple", "demos.source": "bot", "epochs": 2, "timing_episodes": 0}
    with sessions() as session:
        training = submit_job(session, KINDS, "train_student", params)
        session.commit()
    done = run_job_in_process(worker_host, KINDS, training.id, session_factory=sessions)
    assert done.status == JobStatus.SUCCEEDED and done.result is not None, done.error
    policy_id = int(done.result["policy"])
    with sessions() as session:
        name = session.get_one(Policy, policy_id).path
        trained = artifact_store(worker_host, session).local_path(name).read_bytes()
    # The worker's host is gone, its disk with it.
    shutil.rmtree(tmp_path / "worker-host")
    assert not (tmp_path / "web-host").exists()

    with sessions() as session:
        policy = load_stored_policy(session, web_host, policy_id)
        assert policy.metadata["game"] == "apple"
        actor = load_policy_actor(session, web_host, GAMES["apple"], policy_id)
        assert actor.policy_id == policy_id
    with TestClient(create_app(web_host)) as client:
        log_in(client, admin_user)
        download = client.get(f"/console/policies/{policy_id}/file")
        assert download.status_code == 200 and download.content == trained
    assert not (tmp_path / "web-host" / "artifacts" / "policies").exists()


@pytest.fixture
def stored_clips(migrated_engine: Engine, db_url: str, tmp_path: Path) -> list[tuple[str, bytes]]:
    """Two clips stored by a worker's host (its own data directory), rows without a study."""
    worker_host = host_settings(db_url, tmp_path / "worker-host")
    clips = []
    with make_session_factory(migrated_engine)() as session:
        store = artifact_store(worker_host, session)
        for k, data in enumerate([os.urandom(300_000), os.urandom(5_000)]):
            token = f"token{k}-" + hashlib.sha256(data).hexdigest()[:20]
            stored = store.put_stream(f"clips/{token}.mp4", io.BytesIO(data))
            session.add(Clip(token=token, frames=30, path=f"clips/{token}.mp4",
                             sha256=stored.sha256))  # fmt: skip
            clips.append((token, data))
        session.commit()
    shutil.rmtree(tmp_path / "worker-host", ignore_errors=True)
    return clips


def test_a_clip_stored_on_one_host_is_served_by_another_whole_and_in_ranges(
    stored_clips: list[tuple[str, bytes]], db_url: str, tmp_path: Path, admin_user: Account
) -> None:
    web_host = host_settings(db_url, tmp_path / "web-host")
    with TestClient(create_app(web_host)) as client:
        anonymous = TestClient(client.app)
        refused = [anonymous.get(f"/clips/{token}.mp4") for token, _ in stored_clips]
        refused.append(anonymous.get("/clips/no-such-token.mp4"))
        assert {(r.status_code, r.text) for r in refused} == {(404, refused[-1].text)}
        log_in(client, admin_user)
        shapes = set()
        for token, data in stored_clips:
            whole = client.get(f"/clips/{token}.mp4")
            assert whole.status_code == 200 and whole.content == data
            part = client.get(f"/clips/{token}.mp4", headers={"Range": "bytes=100-199"})
            assert part.status_code == 206 and part.content == data[100:200]
            assert whole.headers["etag"] == f'"{hashlib.sha256(data).hexdigest()[:32]}"'
            shapes.add(tuple(sorted(set(whole.headers) - {"content-length", "etag"})))
        assert len(shapes) == 1  # the same headers for every clip
        assert not {"last-modified", "x-accel-redirect"} & set(shapes.pop())


def test_behind_the_proxy_a_clip_is_handed_to_nginx_once_its_fetcher_is_checked(
    stored_clips: list[tuple[str, bytes]], db_url: str, tmp_path: Path, admin_user: Account
) -> None:
    web_host = host_settings(db_url, tmp_path / "web-host", accel_redirect=True)
    with TestClient(create_app(web_host)) as client:
        anonymous = TestClient(client.app)
        refused = anonymous.get(f"/clips/{stored_clips[0][0]}.mp4")
        assert refused.status_code == 404 and "x-accel-redirect" not in refused.headers
        log_in(client, admin_user)
        shapes = set()
        for token, data in stored_clips:
            answer = client.get(f"/clips/{token}.mp4")
            assert answer.status_code == 200 and answer.content == b""
            internal = answer.headers["x-accel-redirect"]
            sha = hashlib.sha256(data).hexdigest()
            assert internal == f"{ACCEL_LOCATION}{sha}"
            served = web_host.artifact_cache_dir / "objects" / sha
            assert served.read_bytes() == data and served.stat().st_mtime == FIXED_MTIME
            assert token not in internal
            shapes.add(tuple(sorted(set(answer.headers) - {"x-accel-redirect", "content-length"})))
        assert len(shapes) == 1
        assert not {"etag", "last-modified"} & set(shapes.pop())


@pytest.mark.usefixtures("one_torch_thread")
def test_a_training_stopped_on_one_host_resumes_from_its_checkpoint_on_another(
    migrated_engine: Engine, db_url: str, tmp_path: Path
) -> None:
    first_host = host_settings(db_url, tmp_path / "first-host", checkpoint_every_s=0)
    second_host = host_settings(db_url, tmp_path / "second-host")
    sessions = make_session_factory(migrated_engine)
    with sessions() as session:
        recording = submit_job(session, KINDS, "record_demos", {"bot": "humanlike", "episodes": 2})
        session.commit()
    recorded = run_job_in_process(first_host, KINDS, recording.id, session_factory=sessions)
    assert recorded.status == JobStatus.SUCCEEDED, recorded.error
    params = {"game": "apple", "demos.source": "bot", "epochs": 4, "timing_episodes": 0}
    with sessions() as session:
        training = submit_job(session, KINDS, "train_student", params)
        session.commit()
    stop = threading.Event()

    def stop_after_two_epochs(report: dict[str, Any]) -> None:
        if report["done"] >= 2:
            stop.set()

    stopped = run_job_in_process(
        first_host, KINDS, training.id, stop_after_two_epochs, session_factory=sessions, stop=stop
    )
    assert stopped.status == JobStatus.QUEUED
    shutil.rmtree(tmp_path / "first-host")  # its host is gone, its working copy with it
    seen: list[dict[str, Any]] = []
    resumed = run_job_in_process(
        second_host, KINDS, training.id, seen.append, session_factory=sessions
    )
    assert resumed.status == JobStatus.SUCCEEDED, resumed.error
    assert seen[0]["done"] == 3  # resumed at epoch 3, from the checkpoint in the database
    assert "resumed from its checkpoint" in (resumed.log or "")
    with sessions() as session:
        assert not artifact_store(second_host, session).exists(
            f"checkpoints/job-{training.id}.ckpt"
        )
