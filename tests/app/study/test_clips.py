"""Clips: recorded episodes replay exactly from seed and actions (Apple, racer, Gopher with its
sticky actions), the `render_clips` job writes H.264 MP4s of one format per study under random
tokens, and `GET /clips/{token}.mp4` serves them (byte ranges) only to staff and to participants
whose assignment in an open study holds them (the rules of who:
tests/app/study/test_clip_access.py)."""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import av
import itsdangerous
import numpy as np
import pytest
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.jobs.kinds import JobParamsError
from app.jobs.submit import run_job_in_process, submit_job
from app.models import (
    Assignment,
    Clip,
    Episode,
    EpisodeSource,
    Job,
    JobStatus,
    Participant,
    Study,
    StudySource,
    StudyStatus,
)
from app.settings import Settings
from app.study.clips import (
    ClipError,
    choose_window,
    encode_mp4,
    fit_frame,
    load_episode,
    new_clip_name,
    replay,
)
from app.tasks import KINDS
from app.web.main import SESSION_COOKIE
from tests.artifact_support import store_bytes, stored_path

sqlite_only = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)


def run_kind(settings: Settings, engine: Engine, kind: str, **params: Any) -> Job:
    with make_session_factory(engine)() as session:
        job = submit_job(session, KINDS, kind, params)
        session.commit()
        job_id = job.id
    finished = run_job_in_process(settings, KINDS, job_id)
    assert finished.status == JobStatus.SUCCEEDED, finished.error
    return finished


def record(settings: Settings, engine: Engine, game: str, bot: str, episodes: int = 1) -> list[str]:
    job = run_kind(settings, engine, "record_demos", game=game, bot=bot, episodes=episodes)
    assert job.result is not None
    return list(job.result["episode_ids"])


def probe(path: Path) -> dict[str, Any]:
    """What PyAV reads of an MP4: container and stream tags, codec, format, decoded frames."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        decoded = sum(1 for _ in container.decode(video=0))
        return {
            "container_tags": dict(container.metadata),
            "stream_tags": dict(stream.metadata),
            "audio": len(container.streams.audio),
            "codec": stream.codec_context.name,
            "pix_fmt": stream.codec_context.pix_fmt,
            "width": stream.width,
            "height": stream.height,
            "fps": float(stream.average_rate),
            "frames": decoded,
        }


def first_frame(path: Path) -> np.ndarray:
    with av.open(str(path)) as container:
        frame = next(container.decode(video=0))
        return frame.to_ndarray(format="rgb24")


# -- replay -------------------------------------------------------------------------------------


@sqlite_only
@pytest.mark.parametrize(("game", "bot"), [("apple", "humanlike"), ("racer", "humanlike"),
                                           ("gopher", "heuristic")])  # fmt: skip
def test_a_recorded_episode_replays_its_observations_step_for_step(
    settings: Settings, migrated_engine: Engine, game: str, bot: str
) -> None:
    [episode_id] = record(settings, migrated_engine, game, bot)
    with make_session_factory(migrated_engine)() as session:
        episode = load_episode(session, episode_id)
    replayed = np.stack([state.observation for state in replay(episode, verify=False)])
    assert replayed.shape == episode.observations.shape
    assert np.array_equal(replayed.astype(episode.observations.dtype), episode.observations)
    # The check has teeth: the same actions from another seed (Gopher: sticky actions drawn
    # from ALE's reseeded RNG, Apple: other apples, racer: other obstacles) drift and are refused.
    other = dataclasses.replace(episode, seed=int(episode.seed or 0) + 1)
    with pytest.raises(ClipError, match="replays differently"):
        for _ in replay(other):
            pass


def test_a_window_is_seeded_and_an_episode_shorter_than_it_is_refused() -> None:
    assert choose_window(900, 450, 7) == choose_window(900, 450, 7)
    starts = {choose_window(900, 450, seed) for seed in range(50)}
    assert min(starts) >= 0 and max(starts) <= 450 and len(starts) > 10
    assert choose_window(450, 450, 3) == 0
    with pytest.raises(ClipError, match="fewer than the clip's 450"):
        choose_window(449, 450, 0, "e1")


def test_a_frame_is_scaled_without_distortion_and_letterboxed() -> None:
    frame = np.full((210, 160, 3), 200, dtype=np.uint8)  # Gopher's shape
    frame[50:90, 40:80] = (255, 0, 0)  # a 40x40 square
    fitted = fit_frame(frame, 320, 240)
    assert fitted.shape == (240, 320, 3)
    lit = np.argwhere(fitted.any(axis=2))
    (top, left), (bottom, right) = lit.min(axis=0), lit.max(axis=0)
    assert (top, bottom) == (0, 239)
    assert abs((right - left + 1) - 240 * 160 / 210) <= 1  # same aspect, pillarboxed
    assert not fitted[:, : left - 1].any() and not fitted[:, right + 2 :].any()
    red = np.argwhere((fitted[..., 0] > 200) & (fitted[..., 1] < 60))
    height, width = red.max(axis=0) - red.min(axis=0) + 1
    assert abs(int(height) - int(width)) <= 1


# -- the render_clips job -----------------------------------------------------------------------


@pytest.mark.usefixtures("one_torch_thread")
def test_a_study_gets_clips_of_one_format_under_random_tokens(
    settings: Settings, migrated_engine: Engine
) -> None:
    humanlike = record(settings, migrated_engine, "apple", "humanlike", episodes=2)
    optimal = record(settings, migrated_engine, "apple", "optimal", episodes=1)
    sessions = make_session_factory(migrated_engine)
    with sessions() as session:
        # A "human" source: a recorded episode relabelled as a person's.
        session.get_one(Episode, humanlike[1]).source = EpisodeSource.HUMAN
        study = Study(name="clip-study", game="apple", clip_seconds=2.0, clips_per_source=2, seed=5)
        study.sources = [
            StudySource(name="people", source=EpisodeSource.HUMAN, episode_ids=[humanlike[1]]),
            StudySource(
                name="bot",
                source=EpisodeSource.BOT,
                bot_name="humanlike",
                episode_ids=[humanlike[0]],
            ),  # fmt: skip
            StudySource(
                name="best", source=EpisodeSource.BOT, bot_name="optimal", episode_ids=optimal
            ),  # fmt: skip
        ]
        session.add(study)
        session.commit()
        study_id = study.id

    job = run_kind(settings, migrated_engine, "render_clips", study="clip-study", width=200,
                   height=120, hud=False)  # fmt: skip
    assert job.result is not None and job.result["clips"] == 6
    assert job.result["frames"] == 60 and job.result["fps"] == 30
    assert job.progress["done"] == job.progress["total"] == 6
    assert (job.progress["unit"], job.progress["fraction"]) == ("clips", 1.0)
    with sessions() as session:
        clips = session.scalars(select(Clip).where(Clip.study_id == study_id)).all()
        episode_ids = {str(episode.id) for episode in session.scalars(select(Episode))}
    assert len(clips) == 6 and len({clip.source_id for clip in clips}) == 3
    assert len({clip.token for clip in clips}) == 6
    probes = []
    for clip in clips:
        path = stored_path(settings, clip.path)
        assert clip.path == f"clips/{clip.token}.mp4" and len(clip.token) >= 32
        assert not any(episode_id in clip.token for episode_id in episode_ids)
        assert clip.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
        assert (clip.frames, clip.width, clip.height, clip.fps) == (60, 200, 120, 30)
        data = path.read_bytes()
        assert data.find(b"moov") < data.find(b"mdat")  # +faststart: the index first
        assert b"x264" not in data and b"Lavf" not in data  # no encoder string anywhere
        probes.append(probe(path))
    for found in probes:
        assert found == probes[0]
    assert probes[0]["codec"] == "h264" and probes[0]["pix_fmt"] == "yuv420p"
    assert (probes[0]["width"], probes[0]["height"], probes[0]["fps"]) == (200, 120, 30.0)
    assert probes[0]["frames"] == 60 and probes[0]["audio"] == 0
    assert set(probes[0]["container_tags"]) <= {"major_brand", "minor_version",
                                                "compatible_brands"}  # fmt: skip
    assert probes[0]["stream_tags"].keys() <= {"language", "handler_name"}
    assert probes[0]["stream_tags"].get("handler_name", "VideoHandler") == "VideoHandler"
    assert not {"encoder", "creation_time", "title"} & probes[0]["container_tags"].keys()

    again = run_kind(settings, migrated_engine, "render_clips", study=study_id, width=200,
                     height=120)  # fmt: skip
    assert again.result is not None and again.result["clips"] == 0  # nothing missing


@sqlite_only
@pytest.mark.usefixtures("one_torch_thread")
def test_listed_episodes_get_one_clip_each_and_the_hud_only_when_asked(
    settings: Settings, migrated_engine: Engine
) -> None:
    [episode_id] = record(settings, migrated_engine, "apple", "humanlike")
    sessions = make_session_factory(migrated_engine)
    with sessions() as session, pytest.raises(JobParamsError) as refused:
        submit_job(
            session, KINDS, "render_clips", {"episode_ids": [episode_id], "clip_seconds": 31}
        )
    assert refused.value.problems[0][0] == "episode_ids"
    assert "fewer than" in refused.value.problems[0][1]
    with sessions() as session, pytest.raises(JobParamsError) as refused:
        submit_job(session, KINDS, "render_clips", {"episode_ids": [episode_id], "study": 1})
    assert refused.value.problems[0][0] == "study"

    plain = run_kind(settings, migrated_engine, "render_clips", episode_ids=[episode_id],
                     clip_seconds=1, seed=3)  # fmt: skip
    hud = run_kind(settings, migrated_engine, "render_clips", episode_ids=[episode_id],
                   clip_seconds=1, seed=3, hud=True)  # fmt: skip
    assert plain.result is not None and hud.result is not None
    for job in (plain, hud):  # one clip each, and each run reports it all done
        progress = job.progress
        assert (progress["done"], progress["total"], progress["fraction"]) == (1, 1, 1.0)
    with sessions() as session:
        without = session.get_one(Clip, plain.result["clip_ids"][0])
        with_hud = session.get_one(Clip, hud.result["clip_ids"][0])
    assert without.study_id is None and without.source_id is None
    assert without.start_step == with_hud.start_step and without.frames == 30
    a = first_frame(stored_path(settings, without.path)).astype(int)
    b = first_frame(stored_path(settings, with_hud.path)).astype(int)
    assert np.abs(a[:14, :120] - b[:14, :120]).mean() > 20  # the HUD's corner
    assert np.abs(a[64:, :] - b[64:, :]).mean() < 3  # the same game below it


# -- GET /clips/{token}.mp4 ---------------------------------------------------------------------


@pytest.fixture
def served_clip(
    settings: Settings, migrated_engine: Engine, tmp_path: Path
) -> Iterator[tuple[str, bytes]]:
    token, name = new_clip_name()
    frames = [np.full((64, 64, 3), 10 * k, dtype=np.uint8) for k in range(20)]
    encode_mp4(frames, tmp_path / "clip.mp4", 64, 64, 30)
    data = (tmp_path / "clip.mp4").read_bytes()
    sha256 = store_bytes(settings, name, data)
    with make_session_factory(migrated_engine)() as session:
        session.add(Clip(token=token, frames=20, path=name, sha256=sha256))
        session.commit()
    yield token, data


def admit(engine: Engine, token: str) -> None:
    """Give the newest participant an assignment in an open study holding clip `token` (the
    unknown-or-forbidden rules: tests/app/study/test_clip_access.py)."""
    with make_session_factory(engine)() as session:
        study = Study(name="served", game="apple", clip_seconds=1.0, seed=0,
                      status=StudyStatus.OPEN)  # fmt: skip
        session.add(study)
        session.flush()
        clip = session.scalars(select(Clip).where(Clip.token == token)).one()
        clip.study_id = study.id
        participant = session.scalars(select(Participant).order_by(Participant.id.desc())).first()
        assert participant is not None
        session.add(Assignment(study_id=study.id, participant_id=participant.id, seed=0,
                               order=[{"item": "i", "clips": [clip.id]}], token="a"))  # fmt: skip
        session.commit()


def test_a_clip_is_served_in_ranges_to_staff_and_admitted_participants_only(
    client: Any,
    served_clip: tuple[str, bytes],
    experimenter_user: Any,
    login: Any,
    migrated_engine: Engine,
) -> None:
    token, data = served_clip
    size = len(data)
    url = f"/clips/{token}.mp4"
    missing = client.get(f"/clips/{'A' * len(token)}.mp4")
    anonymous = client.get(url)
    assert missing.status_code == anonymous.status_code == 404
    assert missing.content == anonymous.content

    created = client.post("/api/participants", json={"consent": True})
    assert created.status_code == 201
    assert client.get(url).status_code == 404  # a participant whose assignments lack it

    admit(migrated_engine, token)
    client.app.state.clip_access.grants.clear()  # else refused a few seconds more
    whole = client.get(url)
    assert whole.status_code == 200 and whole.content == data
    assert whole.headers["content-type"] == "video/mp4"
    assert whole.headers["accept-ranges"] == "bytes"
    assert whole.headers["cache-control"].startswith("private")
    assert "content-disposition" not in whole.headers
    assert whole.headers["etag"] == f'"{hashlib.sha256(data).hexdigest()[:32]}"'

    part = client.get(url, headers={"Range": "bytes=0-99"})
    assert part.status_code == 206 and part.content == data[:100]
    assert part.headers["content-range"] == f"bytes 0-99/{size}"
    tail = client.get(url, headers={"Range": "bytes=-50"})
    assert tail.status_code == 206 and tail.content == data[-50:]
    assert tail.headers["content-range"] == f"bytes {size - 50}-{size - 1}/{size}"
    rest = client.get(url, headers={"Range": "bytes=100-"})
    assert rest.status_code == 206 and rest.content == data[100:]
    beyond = client.get(url, headers={"Range": f"bytes={size - 10}-{size + 500}"})
    assert beyond.status_code == 206 and beyond.content == data[-10:]
    for unsatisfiable in (f"bytes={size}-", "bytes=-0"):
        refused = client.get(url, headers={"Range": unsatisfiable})
        assert refused.status_code == 416
        assert refused.headers["content-range"] == f"bytes */{size}"
    ignored = client.get(url, headers={"Range": "bytes=0-1,5-9"})
    assert ignored.status_code == 200 and ignored.content == data
    stale = client.get(url, headers={"Range": "bytes=0-9", "If-Range": '"other"'})
    assert stale.status_code == 200 and stale.content == data
    current = client.get(url, headers={"Range": "bytes=0-9", "If-Range": whole.headers["etag"]})
    assert current.status_code == 206 and current.content == data[:10]
    assert whole.headers["content-length"] == str(size)
    assert part.headers["content-length"] == "100"
    head = client.head(url)
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-length"] == str(size)
    with make_session_factory(migrated_engine)() as session:
        session.scalars(
            select(Study).where(Study.name == "served")
        ).one().status = StudyStatus.CLOSED
        session.commit()
    client.app.state.clip_access.grants.clear()  # else served a few seconds more
    assert client.get(url).status_code == 404

    login(client, experimenter_user)
    staff = client.get(url, headers={"Range": "bytes=10-19"})
    assert staff.status_code == 206 and staff.content == data[10:20]


def asgi_get(app: Any, method: str, path: str, cookie: str) -> tuple[int, bytes]:
    """`method path` sent to the ASGI application itself, with the session cookie and no other
    header: the status, and every body byte the application sends (an HTTP client drops a
    HEAD's body however many bytes were sent)."""
    sent: list[dict[str, Any]] = []
    asked = False

    async def receive() -> dict[str, Any]:
        nonlocal asked
        if not asked:
            asked = True
            return {"type": "http.request", "body": b"", "more_body": False}
        await asyncio.Event().wait()  # no disconnect while the answer is sent
        raise AssertionError("unreachable")

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
             "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"",
             "root_path": "", "headers": [(b"host", b"testserver"),
                                          (b"cookie", f"{SESSION_COOKIE}={cookie}".encode())],
             "client": ("127.0.0.1", 50000), "server": ("testserver", 80)}  # fmt: skip
    asyncio.run(app(scope, receive, send))
    (status,) = [message["status"] for message in sent if message["type"] == "http.response.start"]
    body = b"".join(message.get("body", b"") for message in sent
                    if message["type"] == "http.response.body")  # fmt: skip
    return status, body


@sqlite_only
def test_a_head_sends_no_bytes_and_an_expired_cookie_is_a_strangers(
    client: Any,
    served_clip: tuple[str, bytes],
    experimenter_user: Any,
    login: Any,
    migrated_engine: Engine,
) -> None:
    """A HEAD is answered with no byte of the clip, by the route in front of the application (a
    participant) and by the application's (staff); a request with no Accept header is answered
    like any; a participant's browser asking for HTML is answered by the application's route,
    their own clip too; a session cookie signed longer than `session_max_age_s` ago is no
    one's, as the session middleware has it; and staff's ranges heed `If-Range` too."""
    token, data = served_clip
    url = f"/clips/{token}.mp4"
    assert client.post("/api/participants", json={"consent": True}).status_code == 201
    admit(migrated_engine, token)
    client.app.state.clip_access.grants.clear()
    cookie = client.cookies[SESSION_COOKIE]
    assert asgi_get(client.app, "GET", url, cookie) == (200, data)
    assert asgi_get(client.app, "HEAD", url, cookie) == (200, b"")
    page = client.get(url, headers={"Accept": "text/html"})
    assert page.status_code == 200 and page.content == data

    settings = client.app.state.settings
    secret = settings.resolved_secret_key()

    class SignedLongAgo(itsdangerous.TimestampSigner):
        def get_timestamp(self) -> int:
            return int(time.time()) - settings.session_max_age_s - 60

    payload = itsdangerous.TimestampSigner(secret).unsign(cookie.encode())
    expired = SignedLongAgo(secret).sign(payload).decode()
    client.app.state.clip_access.grants.clear()
    assert asgi_get(client.app, "GET", url, expired)[0] == 404
    assert asgi_get(client.app, "GET", url, cookie)[0] == 200

    login(client, experimenter_user)
    assert asgi_get(client.app, "HEAD", url, client.cookies[SESSION_COOKIE]) == (200, b"")
    stale = client.get(url, headers={"Range": "bytes=0-9", "If-Range": '"other"'})
    assert stale.status_code == 200 and stale.content == data


def test_a_streaming_clip_holds_no_database_connection(
    client: Any, served_clip: tuple[str, bytes], experimenter_user: Any, login: Any
) -> None:
    # Many participants load clips at once: a clip being sent must not keep a connection
    # checked out of the pool until its last byte.
    token, data = served_clip
    login(client, experimenter_user)
    pool = client.app.state.engine.pool
    with client.stream("GET", f"/clips/{token}.mp4") as response:
        assert response.status_code == 200
        first = next(response.iter_bytes())
        assert data.startswith(first)
        assert pool.checkedout() == 0
