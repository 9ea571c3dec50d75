"""Who may fetch a study's clips, as the clip route keeps it in memory (`ClipRoute`,
`ClipAccess`): a participant's own clips while their study is open; a closed study or an ended
token within `GRANT_TTL_S`; a clip their assignments do not hold never; an unknown and a
forbidden token the same 404 after the same work; staff unchanged."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, event, select, update

from app.db import make_session_factory
from app.models import Clip, Participant
from app.study.assignments import ClipFile
from app.web.routes import clips as clip_routes
from app.web.routes.clips import GRANT_TTL_S, ClipGrants, LocalCopies, LocalCopy
from tests.conftest import Account, log_in
from tests.study_support import FAKE_MP4, add_clips, add_policy, study_body

SLUG = "apple-pilot"
SHA256 = hashlib.sha256(FAKE_MP4).hexdigest()


@dataclass
class Joined:
    client: TestClient
    token: str
    clips: list[str]  # the addresses of the clips of their assignment


class ManualClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock(client: Any) -> ManualClock:
    manual = ManualClock()
    client.app.state.clip_access.grants.clock = manual
    client.app.state.clip_access.copies.clock = manual
    return manual


def open_study(client: Any, account: Account, engine: Engine, settings: Any) -> TestClient:
    """A staff client beside `client` (its own cookies), and an open study of three sources,
    two clips each, every clip row with its SHA-256 as the render job writes it."""
    staff = TestClient(client.app)
    log_in(staff, account)
    policy = add_policy(engine)
    body = study_body(policy, items_per_source=1, target_participants=10)
    assert staff.post("/api/studies", json=body).status_code == 201
    add_clips(engine, SLUG, settings)
    with engine.begin() as connection:
        connection.execute(update(Clip).values(sha256=SHA256))
    assert staff.post(f"/api/studies/{SLUG}/open").json()["status"] == "open"
    return staff


@pytest.fixture
def staff(client: Any, experimenter_user: Account, migrated_engine: Engine, settings: Any) -> Any:
    return open_study(client, experimenter_user, migrated_engine, settings)


def join(client: Any) -> Joined:
    person = TestClient(client.app)
    joined = person.post(f"/api/s/{SLUG}/join", json={"consent": True})
    assert joined.status_code == 201, joined.text
    body = joined.json()
    addresses = [address for item in body["assignment"]["items"] for address in item["clips"]]
    return Joined(person, body["token"], addresses)


def every_clip(engine: Engine) -> list[str]:
    with make_session_factory(engine)() as session:
        return [f"/clips/{token}.mp4" for token in session.scalars(select(Clip.token))]


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def shown(response: Any) -> tuple[int, list[tuple[str, str]], bytes]:
    """What a response tells: status, headers (but the date) in order, body."""
    headers = [(k, v) for k, v in response.headers.multi_items() if k.lower() != "date"]
    return response.status_code, headers, response.content


@pytest.fixture
def statements() -> Iterator[list[str]]:
    seen: list[str] = []

    def count(connection: Any, cursor: Any, statement: str, *rest: Any) -> None:
        seen.append(statement)

    event.listen(Engine, "before_cursor_execute", count)
    try:
        yield seen
    finally:
        event.remove(Engine, "before_cursor_execute", count)


def test_a_participant_gets_their_own_clips_with_the_headers_staff_get(
    client: Any, staff: Any, migrated_engine: Engine
) -> None:
    me = join(client)
    assert len(me.clips) == 3
    for address in me.clips:
        mine = me.client.get(address)
        assert mine.status_code == 200 and mine.content == FAKE_MP4
        # The participant's answer (ClipRoute) and the application's (staff) say the same.
        assert shown(mine)[1] == shown(staff.get(address))[1]
        assert mine.headers["vary"] == "Cookie"
        assert mine.headers["etag"] == f'"{SHA256[:32]}"'
        assert "set-cookie" not in mine.headers
    address = me.clips[0]
    size = len(FAKE_MP4)
    part = me.client.get(address, headers={"Range": "bytes=10-19"})
    assert part.status_code == 206 and part.content == FAKE_MP4[10:20]
    assert part.headers["content-range"] == f"bytes 10-19/{size}"
    assert shown(part)[1] == shown(staff.get(address, headers={"Range": "bytes=10-19"}))[1]
    head = me.client.head(address)
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-length"] == str(size)
    refused = me.client.get(address, headers={"Range": f"bytes={size}-"})
    assert refused.status_code == 416
    # By the bearer token alone, as a client without cookies asks.
    cookieless = TestClient(client.app)
    assert cookieless.get(address, headers=bearer(me.token)).content == FAKE_MP4


def test_an_unknown_and_a_forbidden_token_get_the_same_404_after_the_same_work(
    client: Any, staff: Any, migrated_engine: Engine, statements: list[str]
) -> None:
    me, them = join(client), join(client)
    theirs = next(address for address in them.clips if address not in me.clips)
    unknown = "/clips/" + "B" * 22 + ".mp4"
    grants = client.app.state.clip_access.grants
    answers = {}
    for name, address in (("forbidden", theirs), ("unknown", unknown)):
        for who, person, headers in (
            ("cookie", me.client, {}),
            ("token", TestClient(client.app), bearer(me.token)),
        ):
            grants.clear()
            statements.clear()
            missed = person.get(address, headers=headers)  # the caller's clips read first
            read = list(statements)
            statements.clear()
            kept = person.get(address, headers=headers)  # then kept
            answers[name, who] = (shown(missed), shown(kept), read, list(statements))
    for who in ("cookie", "token"):
        assert answers["forbidden", who] == answers["unknown", who]
        missed, kept, read, read_again = answers["unknown", who]
        assert missed == kept and missed[0] == 404
        assert missed[2] == b'{"error":{"code":"not_found","message":"no such clip"}}'
        assert read and read_again == []
    # The application's 404 (what a caller the route leaves to it gets) is the same one.
    assert shown(staff.get(unknown))[:1] == (404,)
    stranger = TestClient(client.app)
    assert (
        shown(stranger.get(theirs))
        == shown(stranger.get(unknown))
        == answers["unknown", "cookie"][0]
    )
    # A malformed token: the same 404 too.
    assert shown(me.client.get("/clips/no%20such.mp4")) == answers["unknown", "cookie"][0]


def test_a_clip_the_assignments_do_not_hold_is_refused_at_once(
    client: Any, staff: Any, migrated_engine: Engine
) -> None:
    me = join(client)
    assert me.client.get(me.clips[0]).status_code == 200  # my clips now kept
    others = [address for address in every_clip(migrated_engine) if address not in me.clips]
    assert len(others) == 3
    for address in others:
        assert me.client.get(address).status_code == 404
        assert me.client.get(address, headers=bearer(me.token)).status_code == 404


def test_a_closed_study_is_refused_once_the_kept_clips_expire(
    client: Any, staff: Any, clock: ManualClock
) -> None:
    me = join(client)
    token_client = TestClient(client.app)
    assert me.client.get(me.clips[0]).status_code == 200
    assert token_client.get(me.clips[0], headers=bearer(me.token)).status_code == 200
    assert staff.post(f"/api/studies/{SLUG}/close").json()["status"] == "closed"
    clock.now += GRANT_TTL_S - 0.5
    assert me.client.get(me.clips[0]).status_code == 200  # within the documented seconds
    clock.now += 1.0
    assert me.client.get(me.clips[0]).status_code == 404
    assert token_client.get(me.clips[0], headers=bearer(me.token)).status_code == 404
    assert staff.get(me.clips[0]).content == FAKE_MP4  # staff still see them


def test_an_ended_token_is_refused_once_the_kept_clips_expire(
    client: Any, staff: Any, clock: ManualClock, migrated_engine: Engine
) -> None:
    me = join(client)
    token_client = TestClient(client.app)
    assert token_client.get(me.clips[0], headers=bearer(me.token)).status_code == 200
    # What a resume on another device does to the first device's token.
    with migrated_engine.begin() as connection:
        connection.execute(
            update(Participant)
            .where(Participant.token_hash == hashlib.sha256(me.token.encode()).hexdigest())
            .values(token_hash=hashlib.sha256(b"the other device's").hexdigest())
        )
    clock.now += GRANT_TTL_S - 0.5
    assert token_client.get(me.clips[0], headers=bearer(me.token)).status_code == 200
    clock.now += 1.0
    assert token_client.get(me.clips[0], headers=bearer(me.token)).status_code == 404
    assert me.client.get(me.clips[0]).status_code == 200  # the cookie still knows them


def test_staff_and_html_pages_are_left_to_the_application(
    client: Any, staff: Any, statements: list[str]
) -> None:
    me = join(client)
    unknown = "/clips/" + "C" * 22 + ".mp4"
    page = me.client.get(unknown, headers={"Accept": "text/html"})
    assert page.status_code == 404 and page.headers["content-type"].startswith("text/html")
    theirs = join(client).clips[0]
    statements.clear()
    assert staff.get(theirs).content == FAKE_MP4  # staff see every clip
    assert statements  # from the database, every time (the login is checked)
    statements.clear()
    assert staff.get(theirs).status_code == 200
    assert statements


def test_behind_nginx_a_participant_gets_the_redirect_staff_get(
    settings: Any, migrated_engine: Engine, experimenter_user: Account
) -> None:
    from app.web.main import create_app

    behind = settings.model_copy(update={"accel_redirect": True})
    with TestClient(create_app(behind)) as client:
        staff = open_study(client, experimenter_user, migrated_engine, behind)
        me = join(client)
        for address in me.clips:
            mine = me.client.get(address)
            assert mine.status_code == 200 and mine.content == b""
            assert mine.headers["x-accel-redirect"].startswith(clip_routes.ACCEL_LOCATION)
            assert shown(mine) == shown(staff.get(address))
        unknown = me.client.get("/clips/" + "D" * 22 + ".mp4")
        assert unknown.status_code == 404 and "x-accel-redirect" not in unknown.headers


def test_the_kept_callers_and_bytes_are_bounded() -> None:
    clock = ManualClock()
    grants = ClipGrants(ttl_s=5.0, max_callers=2, clock=clock)
    files = {"a": ClipFile("clips/a.mp4", None)}
    grants.put(1, files)
    grants.put(2, {})
    assert grants.get(1) == files  # 1 now the most recently asked for
    grants.put(3, {})
    assert len(grants) == 2 and grants.get(2) is None and grants.get(1) == files
    clock.now += 5.0
    assert grants.get(1) is None and grants.get(3) is None and len(grants) == 0

    copies = LocalCopies(max_copies=3, max_bytes=10, recheck_s=10.0, clock=clock)

    def copy(body: bytes | None) -> LocalCopy:
        return LocalCopy(clip_routes.Path("x"), len(body or b""), None, body)

    copies.put("one", copy(b"123456"))
    copies.put("two", copy(b"1234"))
    assert copies.bytes_kept == 10
    copies.put("three", copy(b"12"))  # over 10 bytes: the oldest goes
    assert copies.get("one") is None and copies.bytes_kept == 6
    copies.put("huge", copy(b"x" * 11))  # kept without its bytes
    huge = copies.get("huge")
    assert huge is not None and huge.body is None and copies.bytes_kept == 6
    clock.now += 10.0
    assert copies.get("huge") is None  # a copy without its bytes is looked up again
    assert copies.get("two") is not None  # one with them never needs to be
