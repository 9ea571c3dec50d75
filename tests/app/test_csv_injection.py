"""Every CSV the product writes opens safely in a spreadsheet: text that would run as a formula
(a participant's comment, a Prolific id, a source's label, a file name) is neutralised behind a
single quote (OWASP's rule against CSV injection), numbers, negative ones included, are not: the
study's exports, the α sweep's CSV (and the judge's columns added to it), the judge's CSVs."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select

from agents.evaluate import ScoreSummary
from agents.pipelines.sweep import SweepRow, write_sweep_csv
from app.db import make_session_factory
from app.models import Assignment, Clip, EpisodeSource, StudySource
from app.settings import Settings
from app.study.judging import BEHAVIOUR_COLUMNS
from app.tasks.judge import write_behaviour_csv, write_judge_csv
from app.tasks.sweep import add_csv_columns
from tests.study_support import add_clips, add_policy, study_body


@pytest.fixture
def staff(client: Any, experimenter_user: Any, login: Any) -> Any:
    login(client, experimenter_user)
    return client


FORMULAS = ["=1+1", "+SUM(A1)", "-2+3", "@A1", "\tx", "\rx"]
"""Cells a spreadsheet would run (OWASP's CSV injection): `=`, `+`, `-`, `@`, tab, CR first."""
LABEL = '=HYPERLINK("http://x")'


def test_exports_neutralise_formulas_in_text_and_keep_negative_numbers(
    staff: Any, migrated_engine: Engine, settings: Settings
) -> None:
    policy = add_policy(migrated_engine)
    body = study_body(policy)
    body["sources"][0]["label"] = LABEL
    staff.post("/api/studies", json=body)
    add_clips(migrated_engine, "apple-pilot", settings)
    staff.post("/api/studies/apple-pilot/open")
    person = TestClient(staff.app)
    joined = person.post("/api/s/apple-pilot/join", json={"consent": True, "prolific_pid": "@P1"})
    with make_session_factory(migrated_engine)() as session:
        order = session.scalars(select(Assignment.order)).one()
        human = set(
            session.scalars(
                select(Clip.id)
                .join(StudySource, Clip.source_id == StudySource.id)
                .where(StudySource.source == EpisodeSource.HUMAN)
            )
        )
    items = joined.json()["assignment"]["items"]
    for number, (item, entry) in enumerate(zip(items, order, strict=True)):
        # Every answer wrong: the participant's d′ is negative.
        answer = "machine" if entry["clips"][0] in human else "human"
        comment = FORMULAS[number % len(FORMULAS)]
        posted = {"item": item["item"], "answer": answer, "comment": comment}
        assert person.post("/api/s/apple-pilot/answers", json=posted).status_code == 201
    staff.post("/api/studies/apple-pilot/close")
    cells = {}
    for name in ("labels", "summary", "participants"):
        text = staff.get(f"/api/studies/apple-pilot/export/{name}.csv").text
        rows = list(csv.DictReader(io.StringIO(text, newline="")))
        cells[name] = rows
        for row in rows:
            for value in row.values():
                assert value is not None, (name, row)  # a cell's CR ended no row early
                if value[:1] in ("=", "+", "-", "@", "\t", "\r"):
                    float(value)  # only a number may start so (a negative one)
    comments = {row["comment"] for row in cells["labels"]}
    assert comments == {"'" + formula for formula in FORMULAS}
    assert {row["source_label"] for row in cells["summary"]} >= {"'" + LABEL}
    (person_row,) = cells["participants"]
    assert person_row["prolific_pid"] == "'@P1"
    assert float(person_row["d_prime"]) < 0 and person_row["d_prime"].startswith("-")


def read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def test_the_sweep_csv_and_its_judge_columns_neutralise_formulas(tmp_path: Path) -> None:
    row = SweepRow(0.5, ScoreSummary(2, -1.5, -3.25, -2.0, 0.5), 0.9, 1.0, "=cmd|'/C calc'!A0")
    path = write_sweep_csv([row], tmp_path / "sweep.csv")
    add_csv_columns(path, [{"alpha": 0.5, "average": -2.0, "judge": "@SUM(A1)", "w": -0.5}])
    (written,) = read(path)
    assert written["policy_file"] == "'=cmd|'/C calc'!A0" and written["judge"] == "'@SUM(A1)"
    assert (written["min"], written["average"], written["w"]) == ("-3.25", "-2.0", "-0.5")


def test_the_judge_csvs_neutralise_formulas(tmp_path: Path) -> None:
    summary = dict.fromkeys(BEHAVIOUR_COLUMNS[1:10], -1.25)
    source = {
        "source": LABEL, "kind": "policy", "episodes": 2, "windows": 4, "rate": 0.5,
        "interval": (-0.25, 0.75), "human_interval": (0.1, 0.9),
        "distances": {"speed": {"wasserstein": -0.5}}, "behaviour": {"speed": summary},
    }  # fmt: skip
    judged = read(write_judge_csv([source], ["speed"], tmp_path / "judge.csv"))
    assert judged[0]["source"] == "'" + LABEL
    assert (judged[0]["rate_low"], judged[0]["w_speed"]) == ("-0.25", "-0.5")
    result = {"human": {"behaviour": {"speed": summary}}, "sources": [source],
              "statistics": ["speed"]}  # fmt: skip
    rows = read(write_behaviour_csv(result, tmp_path / "behaviour.csv"))
    assert [row["source"] for row in rows] == ["human", "'" + LABEL]
    assert {row[BEHAVIOUR_COLUMNS[1]] for row in rows} == {"-1.25"}
