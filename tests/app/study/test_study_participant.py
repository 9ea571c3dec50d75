"""Studies on the participant side: join, resume, the balanced seeded order, answers, clips."""

from __future__ import annotations

import csv
import io
from collections import Counter
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import Assignment, Clip, StudySource
from app.settings import Settings
from app.study.opening import clips_by_source
from app.study.order import build_order
from app.study.studies import get_study
from tests.study_support import add_clips, add_policy, study_body

SLUG = "apple-pilot"


def open_study(staff: Any, engine: Engine, settings: Settings, **overrides: Any) -> None:
    policy = add_policy(engine)
    response = staff.post("/api/studies", json=study_body(policy, **overrides))
    assert response.status_code == 201, response.text
    add_clips(engine, overrides.get("slug", SLUG), settings)
    assert staff.post(f"/api/studies/{overrides.get('slug', SLUG)}/open").status_code == 200


@pytest.fixture
def staff(client: Any, experimenter_user: Any, login: Any) -> Any:
    login(client, experimenter_user)
    return client


def participant(staff: Any) -> TestClient:
    return TestClient(staff.app)


def join(person: TestClient, slug: str = SLUG, **fields: Any) -> Any:
    return person.post(f"/api/s/{slug}/join", json={"consent": True, **fields})


def test_join_resume_and_refusals(staff: Any, migrated_engine: Engine, settings: Settings) -> None:
    person = participant(staff)
    assert join(person, "nope").json()["error"]["code"] == "no_such_study"
    policy = add_policy(migrated_engine)
    staff.post("/api/studies", json=study_body(policy))
    assert join(person).status_code == 404  # a draft is not there yet
    add_clips(migrated_engine, SLUG, settings)
    staff.post(f"/api/studies/{SLUG}/open")
    refused = person.post(f"/api/s/{SLUG}/join", json={"consent": False})
    assert refused.status_code == 400 and refused.json()["error"]["code"] == "consent_required"
    assert person.post(f"/api/s/{SLUG}/join", json={"consent": "yes"}).status_code == 422
    first = join(person, prolific_pid="P1", study_id="S", session_id="X")
    assert first.status_code == 201, first.text
    body = first.json()
    assignment = body["assignment"]
    assert body["token"] and set(assignment) == {
        "assignment", "practice", "question", "answers", "items", "next", "completion",
        "resume_code",
    }  # fmt: skip
    assert assignment["answers"] == ["human", "machine"] and assignment["next"] == 0
    assert len(assignment["items"]) == 6 and assignment["completion"] is None
    for item in assignment["items"]:
        assert item["answered"] is False and len(item["clips"]) == 1
        assert item["clips"][0].startswith("/clips/") and item["clips"][0].endswith(".mp4")
    again = join(person)
    assert again.status_code == 200
    assert again.json()["assignment"]["assignment"] == assignment["assignment"]
    # The token alone (no cookie) is the same participant.
    bearer = TestClient(staff.app, headers={"Authorization": f"Bearer {again.json()['token']}"})
    assert bearer.get(f"/api/s/{SLUG}/assignment").json()["assignment"] == assignment["assignment"]
    # The same Prolific id on another device resumes, with the attempt's SESSION_ID.
    other_device = participant(staff)
    assert join(other_device, prolific_pid="P1").json()["error"]["code"] == "resume_refused"
    resumed = join(other_device, prolific_pid="P1", session_id="X")
    assert resumed.status_code == 200
    assert resumed.json()["assignment"]["assignment"] == assignment["assignment"]
    stranger = participant(staff)
    assert stranger.get(f"/api/s/{SLUG}/assignment").json()["error"]["code"] == "no_assignment"


def test_answers_once_in_order_and_complete(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    open_study(staff, migrated_engine, settings)
    person, other = participant(staff), participant(staff)
    items = join(person, prolific_pid="P1").json()["assignment"]["items"]
    others = join(other).json()["assignment"]["items"]
    url = f"/api/s/{SLUG}/answers"
    first = {"item": items[0]["item"], "answer": "human", "comment": "smooth", "response_ms": 900}
    answered = person.post(url, json={**first, "watched_ms": 15000})
    assert answered.status_code == 201 and answered.json() == {"next": 1, "completion": None}
    twice = person.post(url, json=first)
    assert twice.status_code == 409 and twice.json()["error"]["code"] == "already_answered"
    foreign = person.post(url, json={"item": others[0]["item"], "answer": "human"})
    unknown = person.post(url, json={"item": "no-such-token", "answer": "human"})
    assert foreign.status_code == unknown.status_code == 404
    assert foreign.json() == unknown.json()
    assert foreign.json()["error"]["code"] == "no_such_item"
    long = {"item": items[1]["item"], "answer": "human", "comment": "x" * 2001}
    assert person.post(url, json=long).status_code == 422
    assert person.post(url, json={"item": items[1]["item"], "answer": "maybe"}).status_code == 422
    for item in items[1:]:
        outcome = person.post(url, json={"item": item["item"], "answer": "machine"}).json()
    assert outcome["next"] == 6
    assert outcome["completion"] == {
        "code": "C0DE42",
        "redirect": "https://app.prolific.com/submissions/complete?cc=C0DE42",
    }
    view = person.get(f"/api/s/{SLUG}/assignment").json()
    assert all(item["answered"] for item in view["items"]) and view["completion"]
    # A Prolific id that completed the study is refused on another device.
    refused = join(participant(staff), prolific_pid="P1")
    assert refused.status_code == 409 and refused.json()["error"]["code"] == "already_completed"


def test_an_answer_watched_short_of_the_clips_length_is_refused_and_may_be_given_again(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    """The clip's length is its frames over its rate (else the study's `clip_seconds`: 15 s
    here); `watched_ms` more than 250 ms short of it is refused 422 `not_watched` and nothing is
    stored, so the same item may be answered once watched; an answer without `watched_ms` (a
    client that does not measure) is taken."""
    open_study(staff, migrated_engine, settings)
    person = participant(staff)
    items = join(person).json()["assignment"]["items"]
    url = f"/api/s/{SLUG}/answers"
    first = {"item": items[0]["item"], "answer": "human"}
    seek = person.post(url, json={**first, "watched_ms": 1396})
    assert seek.status_code == 422, seek.text
    assert seek.json()["error"]["code"] == "not_watched"
    assert "1396 ms of 15000 ms" in seek.json()["error"]["message"]
    short = person.post(url, json={**first, "watched_ms": 14749})
    assert short.json()["error"]["code"] == "not_watched"
    assert person.get(f"/api/s/{SLUG}/assignment").json()["next"] == 0
    assert person.post(url, json={**first, "watched_ms": 14750}).status_code == 201
    with make_session_factory(migrated_engine)() as session:
        token = items[1]["clips"][0].removeprefix("/clips/").removesuffix(".mp4")
        session.scalars(select(Clip).where(Clip.token == token)).one().fps = 30  # 7,500 ms
        session.commit()
    second = {"item": items[1]["item"], "answer": "machine"}
    assert person.post(url, json={**second, "watched_ms": 7249}).status_code == 422
    assert person.post(url, json={**second, "watched_ms": 7250}).status_code == 201
    assert person.post(url, json={"item": items[2]["item"], "answer": "human"}).status_code == 201


def test_full_and_closed_studies_refuse_newcomers(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    open_study(staff, migrated_engine, settings, target_participants=1)
    person = participant(staff)
    item = join(person).json()["assignment"]["items"][0]["item"]
    assert person.post(f"/api/s/{SLUG}/answers", json={"item": item, "answer": "human"}).is_success
    full = join(participant(staff))
    assert full.status_code == 409 and full.json()["error"]["code"] == "study_full"
    staff.post(f"/api/studies/{SLUG}/close")
    closed = join(participant(staff))
    assert closed.status_code == 409 and closed.json()["error"]["code"] == "study_not_open"
    assert join(person).status_code == 200  # one's own assignment stays readable


def test_clips_are_served_only_to_their_participant_and_staff(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    open_study(staff, migrated_engine, settings, items_per_source=1)
    person, other = participant(staff), participant(staff)
    mine = join(person).json()["assignment"]["items"][0]["clips"][0]
    join(other)
    assert person.get(mine).status_code == 200
    partial = person.get(mine, headers={"Range": "bytes=0-99"})
    assert partial.status_code == 206 and len(partial.content) == 100
    assert staff.get(mine).status_code == 200
    assert participant(staff).get(mine).status_code == 404
    with make_session_factory(migrated_engine)() as session:
        order = session.scalars(select(Assignment.order)).all()
        tokens = dict(session.execute(select(Clip.id, Clip.token)).all())
    person_clips = {tokens[clip] for entry in order[0] for clip in entry["clips"]}
    foreign = [token for token in tokens.values() if token not in person_clips]
    assert foreign, "every clip is in the first assignment"
    assert person.get(f"/clips/{foreign[0]}.mp4").status_code == 404


def test_orders_are_balanced_seeded_and_rotate_clips(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    open_study(staff, migrated_engine, settings, items_per_source=1)
    with make_session_factory(migrated_engine)() as session:
        study = get_study(session, SLUG)
        clips = clips_by_source(session, study)
        source_of = {clip.id: clip.source_id for group in clips.values() for clip in group}
        used: Counter[int] = Counter()
        for number in range(8):
            order = build_order(study, clips, number, seed=1234 + number)
            assert Counter(source_of[entry["clips"][0]] for entry in order) == {
                source.id: 1 for source in study.sources
            }
            used.update(entry["clips"][0] for entry in order)
            again = build_order(study, clips, number, seed=1234 + number)
            assert [e["clips"] for e in again] == [e["clips"] for e in order]
            tokens = [entry["item"] for entry in order]
            assert len(set(tokens)) == len(tokens) and all(len(t) >= 20 for t in tokens)
        assert set(used.values()) == {4}  # each of the 6 clips shown to 4 of 8 participants
        # Balanced positions: over many participants each source is first about equally often.
        firsts = Counter(
            source_of[build_order(study, clips, n, seed=n)[0]["clips"][0]] for n in range(300)
        )
        assert min(firsts.values()) > 60


def test_paired_study_items_hold_a_human_and_a_machine_clip(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    open_study(staff, migrated_engine, settings, design="paired")
    person = participant(staff)
    assignment = join(person).json()["assignment"]
    assert assignment["answers"] == ["left", "right"]
    assert len(assignment["items"]) == 4 and all(len(i["clips"]) == 2 for i in assignment["items"])
    with make_session_factory(migrated_engine)() as session:
        order = session.scalars(select(Assignment.order)).one()
        kinds = dict(
            session.execute(
                select(Clip.id, StudySource.source).join(
                    StudySource, Clip.source_id == StudySource.id
                )
            ).all()
        )
    for entry in order:
        assert sorted(kinds[c].value for c in entry["clips"]).count("human") == 1
    answer = person.post(
        f"/api/s/{SLUG}/answers", json={"item": assignment["items"][0]["item"], "answer": "left"}
    )
    assert answer.status_code == 201


def test_the_study_page_captures_recruiting_ids_and_names_no_source(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    open_study(staff, migrated_engine, settings)
    person = participant(staff)
    page = person.get(f"/s/{SLUG}?PROLIFIC_PID=abc123&STUDY_ID=s1&SESSION_ID=x9")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    html = page.text
    assert 'data-id-prolific-pid="abc123"' in html and 'data-id-session-id="x9"' in html
    assert '<script src="/static/study.js"' in html and "<script>" not in html
    for secret in ("DQN", "Scripted", "optimal", "policy"):
        assert secret not in html
    assert person.get("/s/nope").status_code == 404


def test_participants_csv_ends_with_the_prolific_study_and_session_ids(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    open_study(staff, migrated_engine, settings)
    join(participant(staff), prolific_pid="P1", study_id="S-1", session_id="X-9")
    join(participant(staff))
    staff.post(f"/api/studies/{SLUG}/close")
    text = staff.get(f"/api/studies/{SLUG}/export/participants.csv").text
    header, *rows = csv.reader(io.StringIO(text))
    # An extension: the protocol's columns first, unchanged, the new ones appended.
    assert header[:11] == ["participant", "prolific_pid", "started_at", "completed_at", "answers",
                           "hit_rate", "false_alarm_rate", "d_prime", "criterion", "excluded",
                           "exclusion_reason"]  # fmt: skip
    assert header[11:] == ["prolific_study_id", "prolific_session_id"]
    assert [(row[1], *row[11:]) for row in rows] == [("P1", "S-1", "X-9"), ("", "", "")]


def test_a_study_without_consent_text_shows_the_services_consent(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    open_study(staff, migrated_engine, settings, consent_text="  ")
    html = participant(staff).get(f"/s/{SLUG}").text
    consent = html.split('class="consent-text">', 1)[1].split("</div>", 1)[0]
    assert consent == settings.consent_text and len(consent) > 100
    page = staff.get(f"/experimenter/studies/{SLUG}").text
    assert settings.consent_text in page and "the service's consent text" in page


def test_a_full_study_says_so_before_consent_with_the_way_back_to_the_recruiter(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    """A newcomer to a full study is told so on the study page, before consenting, with a
    link to the study's `return_url` (a recruiter's address that pays nothing, not the
    completion URL); whoever holds a place goes on as before."""
    back = "https://app.prolific.com/submissions/complete?cc=FULL01"
    bad = staff.post("/api/studies", json=study_body(add_policy(migrated_engine), slug="bad",
                                                     return_url="javascript:alert(1)"))  # fmt: skip
    assert bad.status_code == 422 and "return_url" in bad.text
    open_study(staff, migrated_engine, settings, target_participants=1, return_url=back)
    assert staff.get(f"/api/studies/{SLUG}").json()["return_url"] == back
    person = participant(staff)
    assert 'id="consent-box"' in person.get(f"/s/{SLUG}").text  # a place is free
    item = join(person).json()["assignment"]["items"][0]["item"]
    assert person.post(f"/api/s/{SLUG}/answers", json={"item": item, "answer": "human"}).is_success
    page = participant(staff).get(f"/s/{SLUG}?PROLIFIC_PID=P2&STUDY_ID=S&SESSION_ID=X")
    assert page.status_code == 200
    assert "has all the participants it needs" in page.text
    assert 'id="consent-box"' not in page.text
    assert f'href="{back}"' in page.text
    assert 'id="consent-box"' in person.get(f"/s/{SLUG}").text  # the one who answered goes on
