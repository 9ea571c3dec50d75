"""The double-blind rules walked end to end: a study of three sources (people's episodes, a
bot, a policy) opened with real clips (recorded, replayed and encoded by the `render_clips`
job, tiny), then a participant's whole pass through it over HTTP: the page, every script and
style sheet it loads, join, the assignment, every clip (whole and in a range), every answer.
Nothing received — bodies, headers, the clips' bytes and their MP4 metadata — names a source's
label, kind, bot, policy id or episode id; and every clip of the study has the same codec,
size, frame rate and frame count."""

from __future__ import annotations

import io
import json
import re
from typing import Any

import av
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import Clip, Episode, Policy, Study
from app.settings import Settings
from tests.artifact_support import stored_path
from tests.study_support import render_real_clips, study_body

SLUG = "blind-walk"
POLICY_ID = 7349
LABELS = ["Lbl-People-q7", "Lbl-Teacher-x3", "Lbl-Script-k9"]
FORBIDDEN_KEYS = {"source", "source_label", "source_kind", "label", "kind", "policy",
                  "policy_id", "bot", "bot_name", "episode", "episode_id", "score"}  # fmt: skip


class Received:
    """Everything one participant's client got: text (bodies and headers) and clip bytes."""

    def __init__(self) -> None:
        self.texts: list[tuple[str, str]] = []
        self.clips: list[bytes] = []
        self.json: list[Any] = []

    def take(self, what: str, response: Any, clip: bool = False) -> Any:
        assert response.status_code < 400, (what, response.status_code, response.text[:200])
        headers = "\n".join(f"{key}: {value}" for key, value in response.headers.items())
        self.texts.append((what + " headers", headers))
        if clip:
            self.clips.append(response.content)
        else:
            self.texts.append((what, response.text))
            if response.headers.get("content-type", "").startswith("application/json"):
                self.json.append(response.json())
        return response


def json_keys(value: Any) -> set[str]:
    if isinstance(value, dict):
        return set(value) | {key for item in value.values() for key in json_keys(item)}
    if isinstance(value, list):
        return {key for item in value for key in json_keys(item)}
    return set()


def mp4_metadata(data: bytes) -> tuple[dict[str, str], tuple[Any, ...]]:
    with av.open(io.BytesIO(data)) as container:
        stream = container.streams.video[0]
        frames = sum(1 for _ in container.decode(video=0))
        tags = {**dict(container.metadata), **dict(stream.metadata)}
        shape = (stream.codec_context.name, stream.codec_context.pix_fmt, stream.width,
                 stream.height, float(stream.average_rate), frames,
                 len(container.streams.audio))  # fmt: skip
        return tags, shape


@pytest.mark.usefixtures("one_torch_thread")
def test_a_participant_receives_nothing_that_names_a_source(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    sessions = make_session_factory(migrated_engine)
    with sessions() as session:
        session.add(Policy(id=POLICY_ID, name="teacher-net", game="apple", algorithm="bc",
                           path="policies/teacher-net.pt"))  # fmt: skip
        session.commit()
    sources = [
        {"label": LABELS[0], "kind": "human", "demos": {"source": "human"}},
        {"label": LABELS[1], "kind": "policy", "policy": POLICY_ID},
        {"label": LABELS[2], "kind": "bot", "bot": "optimal"},
    ]
    body = study_body(POLICY_ID, slug=SLUG, title="Clips", clip_seconds=1.0, clips_per_source=2,
                      practice=True, sources=sources)  # fmt: skip
    login(client, experimenter_user)
    assert client.post("/api/studies", json=body).status_code == 201
    render_real_clips(settings, migrated_engine, SLUG, width=64, height=48)
    opened = client.post(f"/api/studies/{SLUG}/open")
    assert opened.json()["status"] == "open", opened.text

    with sessions() as session:
        study = session.scalars(select(Study).where(Study.name == SLUG)).one()
        clips = session.scalars(select(Clip).where(Clip.study_id == study.id)).all()
        episode_ids = [str(clip.episode_id) for clip in clips]
        episode_ids += [str(episode.id) for episode in session.scalars(select(Episode))]
        paths = [stored_path(settings, clip.path) for clip in clips]
    assert len(clips) == 6

    # Every clip of the study has one format (read by PyAV from the files themselves).
    shapes = {mp4_metadata(path.read_bytes())[1] for path in paths}
    assert len(shapes) == 1, shapes
    assert shapes.pop() == ("h264", "yuv420p", 64, 48, 30.0, 30, 0)

    got = Received()
    person = TestClient(client.app)
    page = got.take("page", person.get(f"/s/{SLUG}?PROLIFIC_PID=p1"))
    assets = set(re.findall(r'(?:src|href)="(/static/[^"]+)"', page.text))
    # Imported by study.js, and by what it imports.
    assets |= {"/static/practice.js", "/static/stream.js", "/static/gamepad.js"}
    for asset in sorted(assets):
        got.take(asset, person.get(asset))
    joined = got.take("join", person.post(f"/api/s/{SLUG}/join", json={"consent": True}))
    assignment = joined.json()["assignment"]
    for item in assignment["items"]:
        for address in item["clips"]:
            got.take(address, person.get(address), clip=True)
            got.take(address + " range", person.get(address, headers={"Range": "bytes=0-99"}),
                     clip=True)  # fmt: skip
            got.take(address + " head", person.head(address), clip=True)
        answer = {"item": item["item"], "answer": "human", "comment": "", "response_ms": 900,
                  "watched_ms": 1000}  # fmt: skip
        got.take("answer", person.post(f"/api/s/{SLUG}/answers", json=answer))
        got.take("assignment", person.get(f"/api/s/{SLUG}/assignment"))
    got.take("page again", person.get(f"/s/{SLUG}"))
    assert len(assignment["items"]) == 6 and len(got.clips) == 18

    names = [*LABELS, "optimal", "teacher-net", *episode_ids]
    policy_patterns = [
        re.compile(rf"policy\w*\W{{0,4}}{POLICY_ID}\b"),
        re.compile(rf"\b{POLICY_ID}\b"),
    ]
    for what, text in got.texts:
        for name in names:
            assert name.lower() not in text.lower(), (what, name)
        for pattern in policy_patterns:
            assert not pattern.search(text), (what, pattern.pattern)
    for data in got.clips:
        for name in names:
            assert name.encode() not in data, name
            assert name.lower().encode() not in data.lower(), name
        assert str(POLICY_ID).encode() not in data
    for data in {bytes(data) for data in got.clips if len(data) > 100}:
        tags, _ = mp4_metadata(data)
        assert set(tags) <= {"major_brand", "minor_version", "compatible_brands", "language",
                             "handler_name"}, tags  # fmt: skip
        assert not any(name.lower() in json.dumps(tags).lower() for name in names), tags
    for body_json in got.json:
        assert not json_keys(body_json) & FORBIDDEN_KEYS, json_keys(body_json)
