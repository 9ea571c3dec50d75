"""Clips at file-server cost through the real proxy: `humanlike run --web-processes 2` (nginx,
two web processes, PostgreSQL; `tests.test_scaling`'s tier). A clip stored by another host (its
own data directory) is fetched through nginx: the web process checks the fetcher and answers
`X-Accel-Redirect`, nginx sends the bytes from this host's cache, whole, in a range and for
`HEAD`; every clip gets the same headers but for its length (the same fixed `Last-Modified`),
the internal location is never reachable by its URL, and a refused fetch is the same 404."""

from __future__ import annotations

import hashlib
import io
import os

import httpx
from sqlalchemy.orm import Session

from app.artifacts import ArtifactStore, artifact_store
from app.models import Clip, Role
from app.settings import load_settings
from app.web.proxy import ACCEL_LOCATION
from tests.conftest import TEST_SECRET_KEY, Account, log_in
from tests.test_scaling import Tier, tier  # noqa: F401  (the module's tier fixture)


def store_clips(running: Tier, tmp: str) -> list[tuple[str, bytes]]:
    other_host = load_settings(
        data_dir=tmp, database_url=running.engine.url.render_as_string(hide_password=False),
        secret_key=TEST_SECRET_KEY,
    )  # fmt: skip
    clips = []
    with Session(running.engine) as session:
        store: ArtifactStore = artifact_store(other_host, session)
        for size in (200_000, 7_000):
            data = os.urandom(size)
            token = "proxy-" + hashlib.sha256(data).hexdigest()[:24]
            stored = store.put_stream(f"clips/{token}.mp4", io.BytesIO(data))
            session.add(Clip(token=token, frames=30, path=f"clips/{token}.mp4",
                             sha256=stored.sha256))  # fmt: skip
            clips.append((token, data))
        session.commit()
    return clips


def test_nginx_sends_a_clip_the_web_process_allowed_and_nothing_else(
    tier: Tier,  # noqa: F811
    tmp_path: os.PathLike[str],
) -> None:
    clips = store_clips(tier, str(tmp_path))
    with httpx.Client(base_url=tier.base_url, timeout=10) as anonymous:
        refused = [anonymous.get(f"/clips/{token}.mp4") for token, _ in clips]
        refused.append(anonymous.get("/clips/no-such-token.mp4"))
        assert {(r.status_code, r.text) for r in refused} == {(404, refused[-1].text)}
        for _, data in clips:
            sha = hashlib.sha256(data).hexdigest()
            assert anonymous.get(f"{ACCEL_LOCATION}{sha}").status_code == 404
    admin = Account(0, "admin@localhost", "a-first-admin-password", Role.ADMIN)
    with httpx.Client(base_url=tier.base_url, timeout=10) as staff:
        log_in(staff, admin)
        shapes = set()
        for token, data in clips:
            whole = staff.get(f"/clips/{token}.mp4")
            assert whole.status_code == 200 and whole.content == data
            assert whole.headers["content-type"] == "video/mp4"
            assert whole.headers["last-modified"] == "Thu, 01 Jan 1970 00:00:00 GMT"
            part = staff.get(f"/clips/{token}.mp4", headers={"Range": "bytes=10-109"})
            assert part.status_code == 206 and part.content == data[10:110]
            assert part.headers["content-range"] == f"bytes 10-109/{len(data)}"
            head = staff.head(f"/clips/{token}.mp4")
            assert head.status_code == 200 and head.headers["content-length"] == str(len(data))
            assert "x-accel-redirect" not in whole.headers
            assert token not in "".join(whole.headers.values())
            shapes.add(
                tuple(
                    sorted(
                        (k, v)
                        for k, v in whole.headers.items()
                        if k not in ("content-length", "etag", "date")
                    )
                )  # fmt: skip
            )
        assert len(shapes) == 1, shapes
