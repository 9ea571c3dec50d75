"""The machine judge beside the panel on a closed study: a `judge` job submitted with
`study=SLUG` freezes exactly the study's sources' episodes; with its result (set by hand here) the
results page and summary.csv show the judge's rate per source and the Spearman correlation with
the panel's rates, worked by hand; a judge job of other episodes is ignored."""

from __future__ import annotations

import csv
import io
import re
from collections import Counter
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.jobs.kinds import JobParamsError
from app.jobs.submit import submit_job
from app.models import Clip, Job, JobStatus, StudySource, utcnow
from app.settings import Settings
from app.study.exports import SUMMARY_COLUMNS
from app.study.judging import BEHAVIOUR_COLUMNS, spearman
from app.tasks import KINDS
from tests.study_support import add_clips, add_policy, study_body

SLUG = "apple-pilot"
PROTOCOL_COLUMNS = [
    "source_label", "source_kind", "n", "judged_human", "rate", "wilson_low", "wilson_high",
    "p_vs_half", "p_vs_human", "humanness_ratio", "median_response_ms", "score_avg", "score_std",
    "score_min", "score_max",
]  # fmt: skip
# Judged human by the panel, of 4 answers each (2 participants × 2 clips): rates 1, 0, 0.5, 0.75.
PANEL = {"Human": 4, "DQN": 0, "Scripted": 2, "Bot": 3}
# The judge's rates: ranks DQN 1, Bot 2, Human 3, Scripted 4 against the panel's DQN 1,
# Scripted 2, Bot 3, Human 4: Σd² = 0 + 4 + 1 + 1 = 6, ρ = 1 − 6·6 / (4·(16 − 1)) = 0.4;
# t = ρ√(2 / (1 − ρ²)) with 2 degrees of freedom, where F(t) = ½ + t / (2√(2 + t²)) = 0.7:
# p = 2 · (1 − 0.7) = 0.6.
JUDGE = {"DQN": (0.1, 0.05, 0.2), "Scripted": (0.7, 0.5, 0.9), "Bot": (0.4, 0.2, 0.6)}
HUMAN_JUDGE_RATE = 0.6
# The job's behaviour statistics, per source: the median of both statistics and, for a machine
# source, its Wasserstein distance from the human demos with the interval.
BEHAVIOUR: dict[str, tuple[float, tuple[float, float, float] | None]] = {
    "Human": (0.25, None),
    "DQN": (0.0, (0.25, 0.2, 0.3)),
    "Scripted": (0.05, (0.2, 0.1, 0.25)),
    "Bot": (0.22, (0.04, 0.01, 0.08)),
}
STATISTICS = ["reaction_s", "idle_share"]


def stored_summary(median: float) -> dict[str, Any]:
    """A stored distribution summary (`Distribution.summary`) around `median`."""
    steps = (-0.02, -0.01, 0.0, 0.01, 0.02)
    quantiles = {
        f"q{q:02d}": median + step for q, step in zip((5, 25, 50, 75, 95), steps, strict=True)
    }
    return {"unit": "s", "values": 40, "episodes": 2, "mean": median, **quantiles,
            "histogram": {"counts": [40], "edges": [median - 0.02, median + 0.02]}}  # fmt: skip


def distances(label: str) -> dict[str, Any]:
    distance = BEHAVIOUR[label][1]
    assert distance is not None
    w, low, high = distance
    return {name: {"wasserstein": w, "wasserstein_interval": [low, high], "jensen_shannon": 0.5,
                   "jensen_shannon_interval": [0.4, 0.6]} for name in STATISTICS}  # fmt: skip


def test_spearman_by_hand() -> None:
    found = spearman([1.0, 0.0, 0.5, 0.75], [0.6, 0.1, 0.7, 0.4])
    assert found is not None and found["sources"] == 4
    assert found["rho"] == pytest.approx(0.4) and found["p_value"] == pytest.approx(0.6)
    assert spearman([1.0, 0.0], [0.5, 0.2]) is None  # fewer than three sources
    assert spearman([1.0, 0.0, 0.5], [0.5, 0.5, 0.5]) is None  # the judge ties them all
    assert spearman([1.0, 0.0, 0.5, float("nan")], [0.1, 0.2, 0.3, 0.9])["sources"] == 3  # type: ignore[index]


def test_the_results_page_and_summary_show_the_judge_beside_the_panel(
    client: Any, experimenter_user: Any, login: Any, migrated_engine: Engine, settings: Settings
) -> None:
    login(client, experimenter_user)
    body = study_body(add_policy(migrated_engine))
    body["sources"].append({"label": "Bot", "kind": "bot", "bot": "humanlike"})
    assert client.post("/api/studies", json=body).status_code == 201
    add_clips(migrated_engine, SLUG, settings)
    assert client.post(f"/api/studies/{SLUG}/open").status_code == 200
    sessions = make_session_factory(migrated_engine)
    with sessions() as session:
        rows = session.execute(
            select(Clip.token, StudySource.name).join(StudySource, Clip.source_id == StudySource.id)
        ).all()
        names = {f"/clips/{token}.mp4": name for token, name in rows}
    said_human: Counter[str] = Counter()
    for _ in range(2):
        person = TestClient(client.app)
        items = person.post(f"/api/s/{SLUG}/join", json={"consent": True}).json()
        for item in items["assignment"]["items"]:
            label = names[item["clips"][0]]
            answer = "human" if said_human[label] < PANEL[label] else "machine"
            said_human[label] += answer == "human"
            reply = person.post(
                f"/api/s/{SLUG}/answers", json={"item": item["item"], "answer": answer}
            )
            assert reply.status_code == 201
    with sessions() as session:
        # While open, a study's judge would show per-source results and freeze each label's
        # episode ids into the job: refused, and no job is queued.
        with pytest.raises(JobParamsError, match="study: study_open: study 'apple-pilot' is open"):
            submit_job(session, KINDS, "judge", {"study": SLUG})
        session.rollback()
        assert session.scalars(select(Job).where(Job.kind == "judge")).first() is None
    assert client.post(f"/api/studies/{SLUG}/close").status_code == 200

    page = client.get(f"/experimenter/studies/{SLUG}").text
    assert 'id="judge-spearman"' not in page and "judge-rate" not in page
    assert 'id="behaviour-table"' not in page and "behaviour.csv" not in page
    behaviour = client.get(f"/api/studies/{SLUG}/export/behaviour.csv").text
    assert behaviour.splitlines() == [",".join(["source_label", "source_kind", *BEHAVIOUR_COLUMNS])]
    summary = client.get(f"/api/studies/{SLUG}/export/summary.csv").text
    assert summary.splitlines()[0].split(",") == SUMMARY_COLUMNS
    assert SUMMARY_COLUMNS[: len(PROTOCOL_COLUMNS)] == PROTOCOL_COLUMNS
    assert SUMMARY_COLUMNS[len(PROTOCOL_COLUMNS) :] == ["judge_rate", "judge_low", "judge_high"]
    assert all(row["judge_rate"] == "" for row in csv.DictReader(io.StringIO(summary)))

    with sessions() as session:
        with pytest.raises(JobParamsError, match="study"):
            submit_job(session, KINDS, "judge", {"study": SLUG, "bots": ["optimal"]})
        job = submit_job(session, KINDS, "judge", {"study": SLUG})
        study_sources = {s.name: s for s in session.scalars(select(StudySource))}
        # Frozen at submission: exactly the study's episodes, its clip length as the window.
        assert sorted(job.demo_episode_ids) == sorted(study_sources["Human"].episode_ids)
        assert set(job.params["selections"]) == {"DQN", "Scripted", "Bot"}
        for label in ("DQN", "Scripted", "Bot"):
            frozen = job.params["selections"][label]["episodes"]
            assert sorted(frozen) == sorted(study_sources[label].episode_ids)
        assert job.params["window_s"] == 15.0 and job.params["game"] == "apple"
        job.status, job.finished_at = JobStatus.SUCCEEDED, utcnow()
        job.result = {
            "study": SLUG,
            "window_s": 15.0,
            "human": {
                "episodes": 2,
                "rate": HUMAN_JUDGE_RATE,
                "behaviour": {name: stored_summary(BEHAVIOUR["Human"][0]) for name in STATISTICS},
            },
            "statistics": STATISTICS,
            "sources": [
                {
                    "source": label,
                    "rate": rate,
                    "interval": [low, high],
                    "behaviour": {name: stored_summary(BEHAVIOUR[label][0]) for name in STATISTICS},
                    "distances": distances(label),
                }
                for label, (rate, low, high) in JUDGE.items()
            ],
        }
        # A newer judge job of other episodes does not judge this study: it is passed over.
        other = Job(
            kind="judge",
            status=JobStatus.SUCCEEDED,
            params={
                **job.params,
                "selections": {**job.params["selections"], "Bot": {"episodes": ["x"]}},
            },
            demo_episode_ids=job.demo_episode_ids,
            result={"sources": [{"source": "DQN", "rate": 0.99, "interval": [0.9, 1.0]}]},
            finished_at=utcnow(),
        )
        session.add(other)
        session.commit()
        judge_id = job.id

    table = {row["source_label"]: row for row in csv.DictReader(io.StringIO(
        client.get(f"/api/studies/{SLUG}/export/summary.csv").text))}  # fmt: skip
    assert {label: table[label]["rate"] for label in PANEL} == {
        "Human": "1", "DQN": "0", "Scripted": "0.5", "Bot": "0.75",
    }  # fmt: skip
    for label, (rate, low, high) in JUDGE.items():
        assert [table[label][c] for c in ("judge_rate", "judge_low", "judge_high")] == [
            f"{rate:g}",
            f"{low:g}",
            f"{high:g}",
        ]
    assert table["Human"]["judge_rate"] == "0.6" and table["Human"]["judge_low"] == ""

    page = client.get(f"/experimenter/studies/{SLUG}").text
    assert page.count('class="judge-rate"') == 4
    assert '<td class="judge-rate">0.1 (0.05–0.2)</td>' in page
    assert '<td class="judge-rate">0.6</td>' in page
    spearman_line = page[page.index('id="judge-spearman"') :].split("</p>")[0]
    assert f"job {judge_id}" in spearman_line and "15.0 s windows" in spearman_line
    assert "ρ = 0.4 (p = 0.6)" in spearman_line and "over 4 sources" in spearman_line

    # The behaviour statistics beside them: per statistic (the job's order), a row per source in
    # the results' order; the human source shows the human demos' values and no distance.
    rows = re.findall(
        r'<tr class="behaviour-row" data-statistic="([a-z_]+)" data-source="(\w+)">(.*?)</tr>',
        page,
        re.S,
    )
    order = ["Human", "DQN", "Scripted", "Bot"]
    assert [(statistic, label) for statistic, label, _ in rows] == [
        (statistic, label) for statistic in STATISTICS for label in order
    ]
    cells = {(statistic, label): re.findall(r"<td[^>]*>(.*?)</td>", row, re.S)
             for statistic, label, row in rows}  # fmt: skip
    assert cells["reaction_s", "DQN"][:9] == [
        "reaction_s (s)", "DQN", "policy", "40", "-0.02", "-0.01", "0.0", "0.01", "0.02",
    ]  # fmt: skip
    assert cells["reaction_s", "DQN"][9:] == ["0.25 (0.2–0.3)", "0.5 (0.4–0.6)"]
    assert cells["idle_share", "Bot"][6] == "0.22" and cells["idle_share", "Bot"][9] == (
        "0.04 (0.01–0.08)"
    )
    assert cells["reaction_s", "Human"][6] == "0.25" and cells["reaction_s", "Human"][9:] == [
        "",
        "",
    ]
    assert f"/api/studies/{SLUG}/export/behaviour.csv" in page

    exported = list(csv.DictReader(io.StringIO(
        client.get(f"/api/studies/{SLUG}/export/behaviour.csv").text)))  # fmt: skip
    assert [(row["statistic"], row["source_label"]) for row in exported] == [
        (statistic, label) for statistic in STATISTICS for label in order
    ]
    by_key = {(row["statistic"], row["source_label"]): row for row in exported}
    scripted = by_key["reaction_s", "Scripted"]
    assert scripted["source_kind"] == "bot" and scripted["q50"] == "0.05"
    assert [scripted[c] for c in ("wasserstein", "wasserstein_low", "wasserstein_high")] == [
        "0.2",
        "0.1",
        "0.25",
    ]
    assert by_key["idle_share", "Human"]["q95"] == "0.27"
    assert by_key["idle_share", "Human"]["wasserstein"] == ""
