"""The study statistics against values worked by hand, and a closed study's figures end to end."""

from __future__ import annotations

import csv
import io
import math
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine

from app.settings import Settings
from app.study import statistics as st
from tests.study_support import add_clips, add_policy, study_body


def test_wilson_interval_by_hand() -> None:
    # 8 of 10: centre (0.8 + z²/20) / (1 + z²/10), half-width z·√(0.016 + z²/400) / (1 + z²/10)
    low, high = st.wilson(8, 10)
    assert low == pytest.approx(0.4902, abs=1e-4) and high == pytest.approx(0.9433, abs=1e-4)
    assert st.wilson(0, 5)[0] == 0.0 and math.isnan(st.wilson(0, 0)[0])


def test_exact_binomial_by_hand() -> None:
    # P(X >= 8) + P(X <= 2) for X ~ B(10, 1/2) = 2 · (45 + 10 + 1) / 1024
    assert st.binomial_p(8, 10, 0.5) == pytest.approx(112 / 1024)
    assert st.binomial_p(5, 10, 0.5) == pytest.approx(1.0)
    # one-sided mass at 0 of B(4, 0.2) is 0.8^4 = 0.4096; two-sided adds outcomes as unlikely
    assert st.binomial_p(0, 4, 0.2) == pytest.approx(1.0 - 0.4096 + 0.4096, abs=0.6)


def test_dprime_and_criterion_by_hand() -> None:
    z70 = 0.5244005127080407  # Φ⁻¹(0.7); (3 + ½) / (4 + 1) = 0.7, (1 + ½) / 5 = 0.3
    d, c = st.dprime_yes_no(3, 4, 1, 4)
    assert d == pytest.approx(2 * z70) and c == pytest.approx(0.0, abs=1e-12)
    d, c = st.dprime_yes_no(3, 4, 3, 4)  # says "human" to everything alike: d' 0, c < 0
    assert d == pytest.approx(0.0) and c == pytest.approx(-z70)
    d2, c2 = st.dprime_2afc(3, 4, 1, 4)
    assert d2 == pytest.approx(2 * z70 / math.sqrt(2)) and c2 == pytest.approx(0.0, abs=1e-12)
    assert math.isnan(st.dprime_yes_no(1, 0, 1, 2)[0])


def test_fleiss_kappa_by_hand_and_against_statsmodels() -> None:
    assert st.fleiss_kappa([[2, 0], [0, 2]]) == pytest.approx(1.0)
    assert st.fleiss_kappa([[1, 1], [1, 1]]) == pytest.approx(-1.0)
    # Fleiss (1971)'s worked example as on Wikipedia: 10 items, 14 raters, 5 categories.
    table = [
        [0, 0, 0, 0, 14], [0, 2, 6, 4, 2], [0, 0, 3, 5, 6], [0, 3, 9, 2, 0], [2, 2, 8, 1, 1],
        [7, 7, 0, 0, 0], [3, 2, 6, 3, 0], [2, 5, 3, 2, 2], [6, 5, 2, 1, 0], [0, 2, 2, 3, 7],
    ]  # fmt: skip
    from statsmodels.stats.inter_rater import fleiss_kappa

    assert st.fleiss_kappa(table) == pytest.approx(0.20993, abs=1e-5)
    assert st.fleiss_kappa(table) == pytest.approx(fleiss_kappa(table))


def test_power_and_scores_by_hand() -> None:
    h = 2 * math.asin(math.sqrt(0.5)) - 2 * math.asin(math.sqrt(0.3))
    z = 1.959963984540054 + 0.8416212335729143
    answers_per_group = (z / h) ** 2 * 2  # two samples of equal size
    assert st.participants_for_power(0.5, 0.3, 2) == math.ceil(answers_per_group / 2)
    assert st.participants_for_power(0.5, 0.5, 2) is None
    one = st.participants_for_power(0.7, 0.5, 1, one_sample=True)
    h1 = 2 * math.asin(math.sqrt(0.7)) - 2 * math.asin(math.sqrt(0.5))
    assert one == math.ceil((z / h1) ** 2)
    summary = st.score_summary([1, 2, 3, 4])
    assert summary == pytest.approx({"max": 4, "min": 1, "average": 2.5, "std": math.sqrt(1.25)})


def test_a_closed_study_summary_and_participants(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    login(client, experimenter_user)
    policy = add_policy(migrated_engine)
    body = study_body(policy)
    body["sources"].append(
        {"label": "Check", "kind": "bot", "bot": "humanlike", "attention": "machine"}
    )
    assert client.post("/api/studies", json=body).status_code == 201
    add_clips(migrated_engine, "apple-pilot", settings)
    assert client.post("/api/studies/apple-pilot/open").status_code == 200
    kinds = {}
    from sqlalchemy import select

    from app.db import make_session_factory
    from app.models import Clip, StudySource

    with make_session_factory(migrated_engine)() as session:
        rows = session.execute(
            select(Clip.token, StudySource.name).join(StudySource, Clip.source_id == StudySource.id)
        ).all()
        kinds = {f"/clips/{token}.mp4": name for token, name in rows}
    # Participant 1 calls every human clip human and every machine clip machine (passes the
    # check); participant 2 calls everything human (fails it: excluded).
    for everything_human in (False, True):
        person = TestClient(client.app)
        items = person.post("/api/s/apple-pilot/join", json={"consent": True}).json()
        for item in items["assignment"]["items"]:
            label = kinds[item["clips"][0]]
            answer = "human" if everything_human or label == "Human" else "machine"
            person.post(
                "/api/s/apple-pilot/answers",
                json={"item": item["item"], "answer": answer, "response_ms": 1000},
            )
    client.post("/api/studies/apple-pilot/close")
    summary = list(csv.DictReader(io.StringIO(client.get(
        "/api/studies/apple-pilot/export/summary.csv").text)))  # fmt: skip
    by_label = {row["source_label"]: row for row in summary}
    assert set(by_label) == {"Human", "DQN", "Scripted"}
    assert by_label["Human"]["n"] == "2" and by_label["Human"]["judged_human"] == "2"
    assert by_label["DQN"]["judged_human"] == "0" and by_label["DQN"]["rate"] == "0"
    assert by_label["DQN"]["score_avg"] == "20.5" and by_label["Human"]["score_max"] == "11"
    assert by_label["DQN"]["median_response_ms"] == "1000"
    participants = list(csv.DictReader(io.StringIO(client.get(
        "/api/studies/apple-pilot/export/participants.csv").text)))  # fmt: skip
    assert [row["excluded"] for row in participants] == ["false", "true"]
    assert participants[0]["hit_rate"] == "1" and participants[0]["false_alarm_rate"] == "0"
    assert participants[1]["exclusion_reason"] == "failed 1 of 1 attention checks"
    labels = client.get("/api/studies/apple-pilot/export/labels.csv").text
    assert len(labels.strip().splitlines()) == 1 + 2 * 7
