"""The experimenter's study pages: the list, a study's page (counts only while open, the opening's
buttons and its jobs' pages), and its results after close (tables, κ, the chart, comments,
exclusions, CSV links)."""

from __future__ import annotations

import re
from typing import Any

from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import AuditLog, Clip, Job, JobStatus, Role, StudySource
from app.settings import Settings
from tests.conftest import add_account, form_csrf_token
from tests.study_support import add_clips, add_policy, human_episode, study_body

SLUG = "apple-pilot"
LABELS = ("Human", "DQN", "Scripted")


def test_the_pages_need_staff_and_show_counts_only_while_open(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    assert client.get("/experimenter/studies").status_code == 401
    assert client.get(f"/experimenter/studies/{SLUG}").status_code == 401
    assert client.post(f"/experimenter/studies/{SLUG}/open").status_code in (401, 403)
    login(client, experimenter_user)
    body = study_body(add_policy(migrated_engine))
    assert client.post("/api/studies", json=body).status_code == 201
    draft = client.get(f"/experimenter/studies/{SLUG}")
    assert draft.status_code == 200 and 'id="open-study"' in draft.text
    assert "data-poll-ms" not in draft.text  # nothing to poll before the first step
    csrf = client.headers.pop("X-CSRF-Token")
    assert client.post(f"/experimenter/studies/{SLUG}/open").status_code == 403  # no CSRF
    client.headers["X-CSRF-Token"] = csrf
    add_clips(migrated_engine, SLUG, settings)
    token = form_csrf_token(draft.text)
    opened = client.post(f"/experimenter/studies/{SLUG}/open", data={"csrf_token": token},
                         follow_redirects=False)  # fmt: skip
    assert opened.status_code == 303
    assert client.get("/api/studies/" + SLUG).json()["status"] == "open"

    person = TestClient(client.app)
    assignment = person.post(f"/api/s/{SLUG}/join", json={"consent": True}).json()["assignment"]
    for index, item in enumerate(assignment["items"]):
        answer = {
            "item": item["item"],
            "answer": "human" if index % 2 else "machine",
            "comment": f"note {index}",
            "response_ms": 800 + index,
            "watched_ms": 15000,
        }
        assert person.post(f"/api/s/{SLUG}/answers", json=answer).status_code == 201
    listing = client.get("/experimenter/studies")
    assert listing.status_code == 200 and f'href="/experimenter/studies/{SLUG}"' in listing.text
    page = client.get(f"/experimenter/studies/{SLUG}")
    assert page.status_code == 200 and 'id="close-study"' in page.text
    assert "Answers <strong>6</strong>" in page.text.replace("answers", "Answers")
    # The participants' link in full, and the one to give Prolific, each with a copy button.
    link = f"http://testserver/s/{SLUG}"
    prolific = (f"{link}?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}&amp;STUDY_ID={{{{%STUDY_ID%}}}}"
                "&amp;SESSION_ID={{%SESSION_ID%}}")  # fmt: skip
    assert f'id="participant-url" value="{link}"' in page.text
    assert f'id="prolific-url" value="{prolific}"' in page.text
    assert page.text.count('data-copy="') == 2 and "/static/study_page.js" in page.text
    for label in LABELS[1:]:
        assert label not in page.text
    assert 'id="results"' not in page.text and "note 0" not in page.text
    # No clip preview while open (nor before): counts only, as the double-blind rules say.
    assert "/clips/" not in draft.text and "/clips/" not in page.text and "<video" not in page.text

    # Closing asks to confirm first (what it does, and that it cannot be undone).
    where = f"/experimenter/studies/{SLUG}/close"
    token = form_csrf_token(page.text)
    asked = client.post(where, data={"csrf_token": token}, follow_redirects=False)
    assert asked.status_code == 200 and 'id="confirm-close"' in asked.text
    assert "cannot be opened again" in asked.text and 'name="confirm" value="yes"' in asked.text
    assert client.get("/api/studies/" + SLUG).json()["status"] == "open"
    closed = client.post(where, data={"csrf_token": token, "confirm": "yes"},
                         follow_redirects=False)  # fmt: skip
    assert closed.status_code == 303
    results = client.get(f"/experimenter/studies/{SLUG}").text
    for fragment in ('id="source-table"', 'id="participant-table"', 'id="fleiss-kappa"',
                     'id="rate-chart"', 'class="ci"', 'id="exclusions"', "note 0", "note 5",
                     "export/labels.csv", "export/summary.csv", "export/participants.csv",
                     "1 of 2", "Scripted", "DQN"):  # fmt: skip
        assert fragment in results, fragment
    assert results.count('class="bar"') == 3
    # After close staff preview every clip under its source's label.
    with make_session_factory(migrated_engine)() as session:
        sources = {source.id: source.name for source in session.scalars(select(StudySource))}
        clips = session.scalars(select(Clip).where(Clip.study_id.is_not(None))).all()
        expected = {(sources[clip.source_id], clip.token) for clip in clips}
    previews = re.findall(
        r'data-clip-source="([^"]+)">.*?<video[^>]*src="/clips/([^"]+)\.mp4"', results, re.S
    )
    assert set(previews) == expected and len(expected) == 6
    with make_session_factory(migrated_engine)() as session:
        views = session.scalars(select(AuditLog).where(AuditLog.action == "unblind")).all()
        assert any((view.detail or {}).get("view") == "page" for view in views)


def test_the_staff_home_pages_link_the_study_list(
    client: Any, experimenter_user: Any, admin_user: Any, login: Any
) -> None:
    link = 'href="/experimenter/studies"'
    login(client, experimenter_user)
    assert link in client.get("/experimenter").text
    other = TestClient(client.app)
    login(other, admin_user)
    home = other.get("/admin")
    assert home.status_code == 200 and link in home.text
    assert other.get("/experimenter/studies").status_code == 200


def test_the_new_study_form_needs_staff_and_is_linked_from_the_list(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    assert client.get("/experimenter/studies/new").status_code == 401
    staff = TestClient(client.app)
    login(staff, experimenter_user)
    assert (
        staff.post("/api/studies", json=study_body(add_policy(migrated_engine))).status_code == 201
    )
    add_clips(migrated_engine, SLUG, settings)
    assert staff.post(f"/api/studies/{SLUG}/open").json()["status"] == "open"
    person = TestClient(client.app)
    assert person.post(f"/api/s/{SLUG}/join", json={"consent": True}).status_code in (200, 201)
    assert person.get("/experimenter/studies/new").status_code in (401, 403)
    assert person.get("/api/studies/templates").status_code in (401, 403)

    page = staff.get("/experimenter/studies/new")
    assert page.status_code == 200
    fragments = ('id="study-form"', 'id="study-template"', 'data-field="slug"',
                 'data-field="completion_url"', 'id="source-row"', "study_new.js",
                 'id="policy-list" href="/console/policies"')  # fmt: skip
    for fragment in fragments:
        assert fragment in page.text, fragment
    assert 'href="/experimenter/studies/new"' in staff.get("/experimenter/studies").text


def test_an_experimenter_follows_the_jobs_their_studys_opening_queued_and_no_others(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine
) -> None:
    """The console's job pages are the admins': an experimenter's study page links each job its
    opening queued to a read-only page of its status and progress, on their own study only."""
    login(client, experimenter_user)
    human_episode(migrated_engine)
    assert (
        client.post("/api/studies", json=study_body(add_policy(migrated_engine))).status_code == 201
    )
    assert client.post(f"/api/studies/{SLUG}/open").status_code == 202
    with make_session_factory(migrated_engine)() as session:
        job = session.scalars(select(Job).order_by(Job.id)).first()
        assert job is not None
        job.status, job.progress = JobStatus.RUNNING, {"fraction": 0.25, "done": 1, "total": 4}
        stranger = Job(kind="sleep", params={}, demo_episode_ids=[])
        session.add(stranger)
        session.commit()
        job_id, stranger_id = job.id, stranger.id
    where = f"/experimenter/studies/{SLUG}/jobs/{job_id}"
    page = client.get(f"/experimenter/studies/{SLUG}")
    assert f'href="{where}"' in page.text and "/console/jobs/" not in page.text
    # Opening is under way: the page polls it (static/study_page.js), every 3 s.
    assert f'id="opening" data-slug="{SLUG}" data-poll-ms="3000"' in page.text
    shown = client.get(where)
    assert shown.status_code == 200
    for fragment in ('id="job-status"', "running", "record_demos", "25 %"):
        assert fragment in shown.text, fragment
    assert "cancel" not in shown.text.lower()  # read-only
    assert client.get(f"/console/jobs/{job_id}").status_code == 403
    # A job the opening did not queue, and another experimenter's study: 404 as for no job.
    refused = client.get(f"/experimenter/studies/{SLUG}/jobs/{stranger_id}")
    assert refused.status_code == 404
    other = TestClient(client.app)
    login(other, add_account(migrated_engine, "other@example.org", Role.EXPERIMENTER))
    assert other.get(where).status_code == 404


def test_a_study_too_big_to_open_is_told_in_a_sentence_on_its_page(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    """The page's Open button on a study of more clips than the service opens: the page says
    how many it asks and the bound, in words; the code `too_many_clips` never shows, nor does
    any other text put in the page's address."""
    login(client, experimenter_user)
    body = study_body(add_policy(migrated_engine), clips_per_source=40)  # 3 sources × 40
    assert client.post("/api/studies", json=body).status_code == 201
    draft = client.get(f"/experimenter/studies/{SLUG}")
    refused = client.post(f"/experimenter/studies/{SLUG}/open",
                          data={"csrf_token": form_csrf_token(draft.text)})  # fmt: skip
    assert refused.status_code == 200 and refused.url.path == f"/experimenter/studies/{SLUG}"
    error = re.search(r'id="opening-error" role="alert">([^<]*)<', refused.text)
    assert error, refused.text
    assert error.group(1) == (
        "Opening this study would record and render 120 clips (40 per source × 3 sources); "
        "this service opens studies of at most HUMANLIKE_STUDY_OPEN_MAX_CLIPS "
        f"({settings.study_open_max_clips}): ask for fewer clips per source or fewer sources."
    )
    assert "too_many_clips" not in refused.text
    made_up = client.get(f"/experimenter/studies/{SLUG}?error=<b>anything</b>")
    assert "anything" not in made_up.text
    assert "Opening stopped; try again, or ask an admin." in made_up.text
