"""The answer path's database work: one query for the study and the caller's assignment
(`study_and_mine`) finds what the separate lookups find and refuses what they refuse, with their
error codes; `one_writer` takes SQLite writers one at a time (none fails on the database's lock)
and leaves PostgreSQL's concurrent."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Column, Engine, Integer, MetaData, Table, event, func, insert, select
from sqlalchemy.orm import Session
from starlette.requests import Request

from app.db import make_engine, make_session_factory, one_writer
from app.models import Clip, Label, Participant, StudyStatus, utcnow
from app.study.assignments import AnswerBody, answer_item, participant_clips
from app.study.studies import StudyError
from app.web.errors import ApiError
from app.web.routes.study import _mine, study_and_mine, study_or_404
from app.web.security import hash_token
from tests.app.study.test_study_rules import join, make_study, request_of
from tests.conftest import create_postgres_database, drop_postgres_database


@pytest.fixture
def session(migrated_engine: Engine) -> Iterator[Session]:
    with make_session_factory(migrated_engine)() as opened:
        yield opened


def outcome(lookup: Any, session: Session, request: Request, slug: str) -> Any:
    """What a lookup gave: (study id, assignment id), or the error's status and code."""
    try:
        study, assignment = lookup(session, request, slug)
    except ApiError as error:
        return error.status_code, error.code
    return study.id, assignment.id


def separately(session: Session, request: Request, slug: str) -> Any:
    study = study_or_404(session, slug)
    return study, _mine(session, request, study)


def test_one_query_finds_what_the_separate_lookups_find(session: Session) -> None:
    study = make_study(session)
    other = make_study(session, name="other")
    draft = make_study(session, name="draft")
    me, them = join(session, study), join(session, study)
    elsewhere = join(session, other, me.participant)
    draft_joined = join(session, draft)
    draft.status = StudyStatus.DRAFT
    session.commit()
    requests = [
        request_of(f"Bearer {me.token}"),
        request_of(f"bearer  {me.token} "),
        request_of(participant_id=me.participant.id),
        request_of("Bearer ", participant_id=me.participant.id),
        request_of(f"Bearer {them.token}", participant_id=me.participant.id),
        request_of(),
        request_of(f"Bearer {me.token}x"),
        request_of(f"Basic {me.token}"),
        request_of(participant_id=10**6),
        request_of(participant_id=draft_joined.participant.id),
    ]
    seen = []
    for slug in ("rules", "other", "draft", "nope"):
        for request in requests:
            mine = outcome(study_and_mine, session, request, slug)
            assert mine == outcome(separately, session, request, slug), (slug, request)
            seen.append(mine)
    assert (study.id, me.assignment.id) in seen and (study.id, them.assignment.id) in seen
    assert (other.id, elsewhere.assignment.id) in seen
    assert (404, "no_assignment") in seen and (404, "no_such_study") in seen


def test_a_caller_gets_their_own_assignment_when_its_id_is_not_their_participant_id(
    session: Session,
) -> None:
    """Players of the play page join no study, so participants' ids run ahead of assignments':
    a lookup that matched a participant to the assignment of the same id (rather than to the
    assignment whose `participant_id` is theirs) would hand a caller someone else's."""
    for number in range(3):
        session.add(Participant(token_hash=hash_token(f"player-{number}"), consent_at=utcnow()))
    session.commit()
    study = make_study(session, config={"items_per_source": 1})
    joined = [join(session, study) for _ in range(5)]
    assert all(one.participant.id != one.assignment.id for one in joined)
    ids = {one.assignment.id for one in joined} & {one.participant.id for one in joined}
    assert ids, "some participant's id is another's assignment id"
    for one in joined:
        mine = (study.id, one.assignment.id)
        assert outcome(study_and_mine, session, request_of(f"Bearer {one.token}"), "rules") == mine
        cookie = request_of(participant_id=one.participant.id)
        assert outcome(study_and_mine, session, cookie, "rules") == mine
        clips = {clip for entry in one.assignment.order for clip in entry["clips"]}
        for clip in session.scalars(select(Clip).where(Clip.study_id == study.id)):
            seen = clip.token in participant_clips(session, one.participant.id)
            assert seen == (clip.id in clips)


def writes_at_once(engine: Engine) -> list[str]:
    """Six threads, each writing twenty short transactions that hold the write a moment; the
    errors they met."""
    table = Table("writes", MetaData(), Column("id", Integer, primary_key=True),
                  Column("thread", Integer))  # fmt: skip
    table.metadata.create_all(engine)
    sessions = make_session_factory(engine)
    errors: list[str] = []

    def writer(number: int) -> None:
        for _ in range(20):
            with sessions() as session:
                try:
                    with one_writer(session):
                        session.execute(insert(table).values(thread=number))
                        time.sleep(0.002)
                        session.commit()
                except Exception as error:  # the database's lock refused the write
                    errors.append(f"{type(error).__name__}: {error}")

    threads = [threading.Thread(target=writer, args=(number,)) for number in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not any(thread.is_alive() for thread in threads), "a writer never finished"
    with engine.connect() as connection:
        stored = connection.execute(select(func.count()).select_from(table)).scalar()
    assert stored == 120 - len(errors)
    return errors


def test_an_answer_reads_its_clip_length_with_the_answered_positions(
    session: Session, migrated_engine: Engine
) -> None:
    # Two statements of the answer's own: the insert, then the answered positions and the
    # clip's length together (one round trip fewer than a separate clip lookup). Too short a
    # watch is refused after the insert, which is rolled back: nothing is stored.
    study = make_study(session)
    joined = join(session, study)
    assignment = joined.assignment
    first, second = assignment.order[0], assignment.order[1]
    statements: list[str] = []

    def note(_conn: Any, _cursor: Any, statement: str, *_args: Any) -> None:
        statements.append(statement)

    event.listen(migrated_engine, "before_cursor_execute", note)
    try:
        with pytest.raises(StudyError) as refused:
            answer_item(
                session,
                study,
                assignment,
                AnswerBody(item=first["item"], answer="human", watched_ms=4000),  # fmt: skip
            )
        assert refused.value.code == "not_watched" and "4000 ms of 5000 ms" in refused.value.message
        assert session.scalar(select(func.count()).select_from(Label)) == 0
        session.refresh(study)  # the rollback expired them (a request would end here)
        session.refresh(assignment)
        statements.clear()
        outcome = answer_item(
            session,
            study,
            assignment,
            AnswerBody(item=first["item"], answer="human", watched_ms=4750),  # fmt: skip
        )
        session.commit()
    finally:
        event.remove(migrated_engine, "before_cursor_execute", note)
    assert outcome["next"] == 1
    assert [statement.split()[0] for statement in statements] == ["INSERT", "SELECT"]
    assert "FROM clips" in statements[1] and "FROM labels" in statements[1]
    assert session.scalars(select(Label.item)).all() == [first["item"]]
    assert second["item"] != first["item"]


def test_sqlite_writers_take_turns_and_none_fails_on_the_lock(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'writes.db'}")

    @event.listens_for(engine, "connect")
    def no_busy_wait(dbapi_connection: Any, _record: Any) -> None:
        # Without waiting for the lock, two writers at once fail at once (SQLITE_BUSY).
        dbapi_connection.execute("PRAGMA busy_timeout=0")

    try:
        assert writes_at_once(engine) == []
    finally:
        engine.dispose()


def test_postgresql_writers_are_not_held_to_one() -> None:
    url = create_postgres_database()  # fails, saying why, when PostgreSQL cannot be reached
    engine = make_engine(url)
    both_inside = threading.Barrier(2, timeout=10)
    met: list[bool] = []

    def writer() -> None:
        with make_session_factory(engine)() as session, one_writer(session):
            both_inside.wait()  # a lock held by the other would leave this waiting
            met.append(True)

    threads = [threading.Thread(target=writer) for _ in range(2)]
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=30)
    finally:
        engine.dispose()
        drop_postgres_database(url)
    assert met == [True, True]
