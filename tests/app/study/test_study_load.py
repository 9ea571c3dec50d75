"""200 participants over loopback at once: no answer lost, nobody gets another's item, an answer
is accepted once. Bounded: 32 client threads, each request with a timeout, the whole under 120 s."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import func, select

from app.db import make_engine, make_session_factory
from app.models import Assignment, Label
from app.study.opening import advance_open
from app.study.studies import StudyCreate, create_study, get_study
from app.tasks import KINDS
from tests.conftest import start_server
from tests.study_support import add_clips, add_policy, study_body

PARTICIPANTS = 200
THREADS = 32
DEADLINE_S = 120.0


def one_participant(base_url: str, number: int, deadline: float) -> dict[str, Any]:
    with httpx.Client(base_url=base_url, timeout=30.0) as client:
        joined = client.post(
            "/api/s/load/join", json={"consent": True, "prolific_pid": f"P{number}"}
        )
        assert joined.status_code == 201, joined.text
        assignment = joined.json()["assignment"]
        statuses = []
        for item in assignment["items"]:
            if time.monotonic() > deadline:
                break
            answer = {"item": item["item"], "answer": "human", "comment": f"p{number}"}
            statuses.append(client.post("/api/s/load/answers", json=answer).status_code)
        again = client.post("/api/s/load/answers", json={"item": assignment["items"][0]["item"],
                                                          "answer": "machine"})  # fmt: skip
        mine = client.get("/api/s/load/assignment").json()
        return {
            "assignment": assignment["assignment"],
            "items": [item["item"] for item in assignment["items"]],
            "statuses": statuses,
            "again": again.status_code,
            "completed": mine["completion"] is not None,
            "seen": [item["item"] for item in mine["items"]],
        }


def test_200_participants_answering_at_once(tmp_path: Path) -> None:
    # Every participant joins from this one address: the per-address join limit (30 a minute by
    # default) would refuse the 31st, which is not what this test measures.
    server = start_server(tmp_path / "load", env={"HUMANLIKE_JOINS_PER_WINDOW": "1000"})
    try:
        engine = make_engine(f"sqlite:///{server.data_dir / 'humanlike.db'}")
        policy = add_policy(engine)
        with make_session_factory(engine)() as session:
            spec = StudyCreate.model_validate(
                study_body(policy, slug="load", target_participants=None)
            )
            create_study(session, spec, None)
            session.commit()
        add_clips(engine, "load", server.settings())
        with make_session_factory(engine)() as session:
            step = advance_open(session, get_study(session, "load"), None, KINDS, max_clips=100)
            assert step["status"] == "open"
            session.commit()
        deadline = time.monotonic() + DEADLINE_S
        with ThreadPoolExecutor(THREADS) as pool:
            results = list(
                pool.map(
                    lambda n: one_participant(server.base_url, n, deadline), range(PARTICIPANTS)
                )
            )
        assert all(result["statuses"] == [201] * 6 for result in results)
        assert all(result["again"] == 409 and result["completed"] for result in results)
        assert all(result["seen"] == result["items"] for result in results)
        all_items = [item for result in results for item in result["items"]]
        assert len(set(all_items)) == len(all_items) == PARTICIPANTS * 6
        with make_session_factory(engine)() as session:
            assert session.scalar(select(func.count()).select_from(Label)) == PARTICIPANTS * 6
            for assignment in session.scalars(select(Assignment)):
                items = {entry["item"] for entry in assignment.order}
                labels = session.scalars(
                    select(Label.item).where(Label.assignment_id == assignment.id)
                ).all()
                assert set(labels) == items
        engine.dispose()
    finally:
        server.stop()
