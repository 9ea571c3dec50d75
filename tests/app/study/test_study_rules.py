"""The study's rules below its routes, function by function: the seeded and balanced order of a
participant's items, joining and resuming, what the participant's view holds, how an answer is
stored (once, as what), which clips a participant may fetch, the practice game's assignment,
and how the stored answers are read back (sides, hits, attention checks, exclusions).

Studies, sources and clips are made as rows (no rendering, no HTTP), on SQLite and PostgreSQL;
the routes over these are tested in test_study_participant.py."""

from __future__ import annotations

import base64
import csv
import io
import math
import random
import re
from collections import Counter, defaultdict
from collections.abc import Iterator
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import Engine, event, insert, select
from sqlalchemy.orm import Session
from starlette.requests import Request

from app.db import make_session_factory
from app.models import (
    Answer,
    Assignment,
    AuditLog,
    Clip,
    Episode,
    EpisodeSource,
    EpisodeStatus,
    Label,
    Participant,
    Policy,
    Study,
    StudySource,
    StudyStatus,
    utcnow,
)
from app.play.protocol import ProtocolError
from app.study.assignments import (
    AnswerBody,
    JoinRequest,
    answer_item,
    assignment_view,
    join_study,
    normalise_resume_code,
    participant_clips,
    practice_assignment,
    resume_code,
    shown_answer,
    stored_answer,
)
from app.study.errors import StudyError
from app.study.exports import export_csv
from app.study.labels import label_rows, participant_rows, study_results
from app.study.opening import clips_by_source
from app.study.order import build_order, participant_seed
from app.web.routes import study as study_routes
from app.web.routes.study import caller_clips
from app.web.security import hash_token

MACHINES = ("policy", "bot")


@pytest.fixture
def session(migrated_engine: Engine) -> Iterator[Session]:
    with make_session_factory(migrated_engine)() as opened:
        yield opened


def make_study(
    session: Session,
    *,
    name: str = "rules",
    design: str = "single",
    clips: int = 2,
    status: StudyStatus = StudyStatus.OPEN,
    check: str | None = None,
    check_clips: int = 1,
    **fields: Any,
) -> Study:
    """An open study of a human, a policy and a bot source with `clips` clip rows each, and an
    attention-check source answered `check` (`check_clips` clips) when given."""
    study = Study(
        name=name,
        game="apple",
        design=design,
        status=status,
        clip_seconds=5,
        clips_per_source=clips,
        seed=11,
        **fields,
    )
    kinds = [("Human", EpisodeSource.HUMAN), ("Policy", EpisodeSource.POLICY)]
    kinds.append(("Bot", EpisodeSource.BOT))
    study.sources = [StudySource(name=label, source=kind) for label, kind in kinds]
    if check is not None:
        study.sources.append(
            StudySource(name="Check", source=EpisodeSource.BOT, attention_answer=check)
        )
    session.add(study)
    session.flush()
    for source in study.sources:
        for _ in range(check_clips if source.attention_answer else clips):
            token = f"t{random.getrandbits(64):x}"
            session.add(
                Clip(
                    token=token,
                    study_id=study.id,
                    source_id=source.id,
                    frames=75,
                    path=f"clips/{token}.mp4",
                )
            )
    session.commit()
    return study


def source_of(session: Session, study: Study) -> dict[int, StudySource]:
    sources = {source.id: source for source in study.sources}
    return {clip.id: sources[clip.source_id] for group in clips_by_source(session, study).values()
            for clip in group}  # fmt: skip


PLACE_EXPIRY_S = 3600.0


def join(session: Session, study: Study, caller: Participant | None = None, **fields: Any) -> Any:
    secret_key = fields.pop("secret_key", "")
    request = JoinRequest(consent=fields.pop("consent", True), **fields)
    token = f"token-{random.getrandbits(64):x}"
    joined = join_study(
        session, study, caller, request, token, hash_token(token), place_expiry_s=PLACE_EXPIRY_S,
        secret_key=secret_key,
    )  # fmt: skip
    session.commit()
    return joined


def answer(session: Session, study: Study, assignment: Assignment, **fields: Any) -> Any:
    result = answer_item(session, study, assignment, AnswerBody(**fields))
    session.commit()
    return result


def refusal(error: pytest.ExceptionInfo[StudyError]) -> tuple[int, str]:
    return error.value.status, error.value.code


# -- the order --------------------------------------------------------------------------------


def test_an_item_token_is_fresh_randomness_that_carries_nothing_of_its_source(
    session: Session,
) -> None:
    """The item token a participant answers by is 128 random bits (22 URL-safe characters),
    unique over everyone's items: no part of it is shared by the items of one source (as a part
    made of the source's id would be), and drawing the same order again, same seed, same clips,
    gives new tokens (a token derived from the source, clip or seed would come back)."""
    study = make_study(session, clips=3, check="machine")
    kinds = source_of(session, study)
    clips = clips_by_source(session, study)
    by_source: dict[int, list[str]] = defaultdict(list)
    tokens = []
    for number in range(12):
        order = build_order(study, clips, number, seed=number)
        again = build_order(study, clips, number, seed=number)
        assert [entry["clips"] for entry in again] == [entry["clips"] for entry in order]
        assert not {entry["item"] for entry in again} & {entry["item"] for entry in order}
        for entry in order:
            tokens.append(entry["item"])
            by_source[kinds[entry["clips"][0]].id].append(entry["item"])
    assert len(set(tokens)) == len(tokens)
    for token in tokens:
        assert re.fullmatch(r"[A-Za-z0-9_-]{22}", token), token
        assert len(base64.urlsafe_b64decode(token + "==")) == 16
    assert len(by_source) == 4  # three judged sources and the check
    for items in by_source.values():
        assert len(items) >= 12
        for position in range(22):
            assert len({item[position] for item in items}) > 1, (position, items)


def test_every_block_of_the_order_holds_one_item_of_each_judged_source(session: Session) -> None:
    study = make_study(session, clips=3)
    kinds = source_of(session, study)
    clips = clips_by_source(session, study)
    for number in range(4):
        order = build_order(study, clips, number, seed=100 + number)
        assert len(order) == 9
        for block in range(3):
            names = {kinds[entry["clips"][0]].name for entry in order[3 * block : 3 * block + 3]}
            assert names == {"Human", "Policy", "Bot"}, (number, block, order)
        assert all(entry["check"] is None and len(entry["clips"]) == 1 for entry in order)
        assert len({entry["item"] for entry in order}) == 9


def test_the_clips_a_participant_sees_rotate_with_their_number(session: Session) -> None:
    study = make_study(session, clips=4, config={"items_per_source": 2})
    clips = clips_by_source(session, study)
    human = study.sources[0]
    ids = [clip.id for clip in clips[human.id]]

    def humans_seen(number: int) -> set[int]:
        order = build_order(study, clips, number, seed=number)
        return {entry["clips"][0] for entry in order} & set(ids)

    assert len(build_order(study, clips, 0, seed=0)) == 6  # items_per_source, not clips_per_source
    assert humans_seen(0) == {ids[0], ids[1]}
    assert humans_seen(1) == {ids[2], ids[3]}
    assert humans_seen(2) == {ids[0], ids[1]}


def test_a_participant_is_never_shown_more_items_of_a_source_than_it_has_clips(
    session: Session,
) -> None:
    study = make_study(session, clips=2, config={"items_per_source": 5})
    order = build_order(study, clips_by_source(session, study), 3, seed=3)
    assert len(order) == 6
    assert len({entry["clips"][0] for entry in order}) == 6


def test_the_order_is_drawn_from_the_seed(session: Session) -> None:
    study = make_study(session, clips=4)
    clips = clips_by_source(session, study)

    def shown(seed: int) -> list[list[int]]:
        return [entry["clips"] for entry in build_order(study, clips, 0, seed)]

    assert shown(5) == shown(5)
    assert len({str(shown(seed)) for seed in range(6)}) > 1
    assert participant_seed(11, 0) == participant_seed(11, 0)
    assert len({participant_seed(11, number) for number in range(50)}) == 50
    assert participant_seed(11, 0) != participant_seed(12, 0)
    assert all(0 <= participant_seed(11, number) < 2**31 for number in range(50))
    # The seed is stored with the order; the same study and number keep drawing the same one.
    assert (participant_seed(11, 0), participant_seed(11, 7)) == (1181230768, 1375889570)


def test_an_attention_check_is_one_item_never_first_with_its_known_answer(
    session: Session,
) -> None:
    study = make_study(session, clips=1, check="machine")
    kinds = source_of(session, study)
    clips = clips_by_source(session, study)
    positions = Counter()
    for number in range(40):
        order = build_order(study, clips, number, seed=number)
        checks = [i for i, entry in enumerate(order) if entry["check"] is not None]
        assert len(order) == 4 and len(checks) == 1
        (position,) = checks
        assert order[position]["check"] == "machine"
        assert kinds[order[position]["clips"][0]].name == "Check"
        positions[position] += 1
    assert 0 not in positions
    assert set(positions) == {1, 2, 3}  # anywhere after the first item, the last place included


@pytest.mark.parametrize(
    ("design", "clips", "items_per_source", "checks"),
    [("single", 2, None, 1), ("single", 4, 2, 1), ("single", 3, 2, 2), ("paired", 4, 2, 1)],
)
def test_attention_check_clips_are_in_as_many_assignments_as_the_judged_clips(
    session: Session, design: str, clips: int, items_per_source: int | None, checks: int
) -> None:
    """Participants comparing their studies cannot spot a check by how often its clip comes
    round: every clip shown is in the same number of assignments, the checks' too, with as few
    check items as that allows (`checks` per participant)."""
    config = {"items_per_source": items_per_source} if items_per_source else {}
    study = make_study(
        session, design=design, clips=clips, check="machine", check_clips=clips, config=config
    )
    kinds = source_of(session, study)
    clips_of = clips_by_source(session, study)
    assignments: Counter[int] = Counter()
    for number in range(12):
        order = build_order(study, clips_of, number, seed=number)
        assert sum(entry["check"] is not None for entry in order) == checks
        shown = {
            clip
            for entry in order
            for clip in entry["clips"]
            if design == "single" or kinds[clip].source != EpisodeSource.HUMAN
        }
        assignments.update(shown)
    by_kind: dict[str, set[int]] = defaultdict(set)
    for clip, count in assignments.items():
        by_kind["check" if kinds[clip].attention_answer else "judged"].add(count)
    assert by_kind["check"] == by_kind["judged"] and len(by_kind["judged"]) == 1, by_kind


def test_a_paired_item_is_a_machine_clip_beside_a_human_clip_on_a_random_side(
    session: Session,
) -> None:
    study = make_study(session, design="paired", clips=2, check="machine")
    kinds = source_of(session, study)
    clips = clips_by_source(session, study)
    sides: Counter[str] = Counter()
    for number in range(20):
        order = build_order(study, clips, number, seed=number)
        assert len(order) == 5  # 2 policy + 2 bot items, and the check
        humans_used: Counter[int] = Counter()
        for entry in order:
            left, right = (kinds[clip].source for clip in entry["clips"])
            assert sorted([left.value, right.value]).count("human") == 1, entry
            human_side = "left" if left == EpisodeSource.HUMAN else "right"
            sides[human_side] += 1
            humans_used[entry["clips"][0 if human_side == "left" else 1]] += 1
            if entry["check"] is not None:
                assert entry["check"] == human_side  # the check's answer is the human's side
        assert sorted(humans_used.values()) == [2, 3]  # the two human clips take turns
    assert min(sides.values()) > 30


def test_the_human_clips_partner_a_participants_items_in_turn_from_their_number(
    session: Session,
) -> None:
    """Participant n's items take the human clips in turn from n × items_per_source on, so the
    human clips are used evenly over the participants."""
    study = make_study(session, design="paired", clips=3, config={"items_per_source": 1})
    kinds = source_of(session, study)
    clips = clips_by_source(session, study)
    humans = sorted(clip.id for clip in clips[study.sources[0].id])
    for number in range(6):
        order = build_order(study, clips, number, seed=number)
        assert len(order) == 2  # a policy and a bot item
        partners = {clip for entry in order for clip in entry["clips"]
                    if kinds[clip].source == EpisodeSource.HUMAN}  # fmt: skip
        assert partners == {humans[number % 3], humans[(number + 1) % 3]}, number


def test_a_source_with_fewer_clips_than_the_others_fills_fewer_blocks(session: Session) -> None:
    study = make_study(session, clips=2, config={"items_per_source": 3})
    token = f"t{random.getrandbits(64):x}"
    session.add(Clip(token=token, study_id=study.id, source_id=study.sources[0].id, frames=75,
                     path=f"clips/{token}.mp4"))  # fmt: skip
    session.commit()
    kinds = source_of(session, study)
    for number in range(3):
        order = build_order(study, clips_by_source(session, study), number, seed=number)
        names = [kinds[entry["clips"][0]].name for entry in order]
        assert len(names) == 7, names  # three human clips, two of each machine
        assert set(names[0:3]) == set(names[3:6]) == {"Human", "Policy", "Bot"}
        assert names[6] == "Human"


# -- joining ----------------------------------------------------------------------------------


def test_joining_needs_consent_and_an_open_study(session: Session) -> None:
    study = make_study(session)
    with pytest.raises(StudyError) as refused:
        join(session, study, consent=False)
    assert refusal(refused) == (400, "consent_required")
    closed = make_study(session, name="closed", status=StudyStatus.CLOSED)
    with pytest.raises(StudyError) as refused:
        join(session, closed)
    assert refusal(refused) == (409, "study_not_open")
    assert session.scalar(select(Assignment.id)) is None


def test_a_new_participant_gets_a_token_an_assignment_and_their_recruiting_ids(
    session: Session,
) -> None:
    study = make_study(session)
    ids = {"prolific_pid": "P1", "study_id": "S1", "session_id": "X1", "worker_id": "W1",
           "assignment_id": "A1", "hit_id": "H1"}  # fmt: skip
    joined = join(session, study, user_agent="Browser/1", consent_version="v2", **ids)
    assert joined.created and joined.token is not None
    person = joined.participant
    assert person.token_hash == hash_token(joined.token)
    assert person.consent_at is not None
    assert (person.consent_version, person.user_agent) == ("v2", "Browser/1")
    stored = (person.prolific_pid, person.prolific_study_id, person.prolific_session_id,
              person.mturk_worker_id, person.mturk_assignment_id, person.mturk_hit_id)  # fmt: skip
    assert stored == ("P1", "S1", "X1", "W1", "A1", "H1")
    assignment = joined.assignment
    assert assignment.seed == participant_seed(study.seed, 0)
    expected = build_order(study, clips_by_source(session, study), 0, assignment.seed)
    assert [e["clips"] for e in assignment.order] == [e["clips"] for e in expected]
    assert assignment.token and assignment.token != joined.token
    second = join(session, study)
    assert second.assignment.seed == participant_seed(study.seed, 1)


def test_a_participant_who_joined_gets_their_own_assignment_back_even_once_closed(
    session: Session,
) -> None:
    study = make_study(session)
    first = join(session, study)
    study.status = StudyStatus.CLOSED
    session.commit()
    again = join(session, study, first.participant)
    assert (again.created, again.token) == (False, None)
    assert again.assignment.id == first.assignment.id
    # Another study's assignment is not this one's.
    other = make_study(session, name="other")
    elsewhere = join(session, other, first.participant)
    assert elsewhere.created and elsewhere.assignment.id != first.assignment.id
    assert elsewhere.participant.id == first.participant.id  # consented: the same person
    assert elsewhere.token is None


def test_a_recruit_on_another_device_resumes_with_the_attempts_id_until_completed(
    session: Session,
) -> None:
    study = make_study(session, clips=1)
    first = join(session, study, prolific_pid="P7", session_id="X7", worker_id="W7",
                 assignment_id="A7")  # fmt: skip
    refused_ones = [
        {"prolific_pid": "P7"},
        {"prolific_pid": "P7", "session_id": "X8"},
        {"prolific_pid": "P7", "assignment_id": "A7"},  # another recruiter's attempt id
        {"worker_id": "W7", "session_id": "X7"},
        {"worker_id": "W7"},
    ]
    for recruit in refused_ones:
        with pytest.raises(StudyError) as refused:
            join(session, study, **recruit)
        assert refusal(refused) == (409, "resume_refused"), recruit
    tokens = [first.participant.token_hash]
    for recruit in ({"prolific_pid": "P7", "session_id": "X7"},
                    {"worker_id": "W7", "assignment_id": "A7"}):  # fmt: skip
        resumed = join(session, study, **recruit)
        assert resumed.created is False and resumed.token is not None
        assert resumed.assignment.id == first.assignment.id
        assert resumed.participant.token_hash == hash_token(resumed.token)
        assert resumed.participant.replaced_token_hash == tokens[-1]  # the ended one, kept
        tokens.append(resumed.participant.token_hash)
    resumes = session.scalars(select(AuditLog).where(AuditLog.action == "participant.resume"))
    assert [(entry.target, entry.detail) for entry in resumes] == [
        ("rules", {"participant": first.participant.id, "assignment": first.assignment.id,
                   "by": by}) for by in ("session_id", "assignment_id")
    ]  # fmt: skip
    assert join(session, study, prolific_pid="P8").created  # another recruit is another person
    for entry in first.assignment.order:
        answer(session, study, first.assignment, item=entry["item"], answer="human")
    with pytest.raises(StudyError) as refused:
        join(session, study, prolific_pid="P7")
    assert refusal(refused) == (409, "already_completed")


def test_a_resume_code_resumes_its_own_assignment_in_its_own_study_until_completed(
    session: Session,
) -> None:
    """The code of an assignment (under the service's key) resumes that one: not under another
    key or without one, not another study's, not a code one digit off; a blank code is none.
    The resume ends the first device's token (kept as the replaced one), is audit-logged
    `by: resume_code`, and a completed assignment's code is `already_completed`."""
    key = "rules-key"
    study = make_study(session, clips=1)
    first, second = join(session, study), join(session, study)
    code = resume_code(key, first.assignment.token)
    elsewhere = join(session, make_study(session, name="other")).assignment.token
    last = "0" if code[-1] != "0" else "1"
    wrong_ones = [
        (resume_code("another key", first.assignment.token), key),
        (resume_code(key, elsewhere), key),
        (code[:-1] + last, key),
        (code, ""),
        (resume_code("", first.assignment.token), ""),  # without a key there are no codes
    ]
    for wrong, secret in wrong_ones:
        with pytest.raises(StudyError) as refused:
            join(session, study, resume_code=wrong, secret_key=secret)
        assert refusal(refused) == (409, "resume_refused"), (wrong, secret)
    assert join(session, study, resume_code=" ", secret_key=key).created  # none: a newcomer
    ended = first.participant.token_hash
    resumed = join(session, study, resume_code=code.lower(), secret_key=key)
    assert resumed.created is False and resumed.token is not None
    assert resumed.assignment.id == first.assignment.id
    assert resumed.participant.token_hash == hash_token(resumed.token)
    assert resumed.participant.replaced_token_hash == ended
    theirs = join(session, study, resume_code=resume_code(key, second.assignment.token),
                  secret_key=key)  # fmt: skip
    assert theirs.assignment.id == second.assignment.id
    resumes = session.scalars(select(AuditLog).where(AuditLog.action == "participant.resume"))
    assert [(entry.target, entry.detail) for entry in resumes] == [
        ("rules", {"participant": joined.participant.id, "assignment": joined.assignment.id,
                   "by": "resume_code"}) for joined in (first, second)
    ]  # fmt: skip
    for entry in first.assignment.order:
        answer(session, study, first.assignment, item=entry["item"], answer="human")
    with pytest.raises(StudyError) as refused:
        join(session, study, resume_code=code, secret_key=key)
    assert refusal(refused) == (409, "already_completed")
    assert refused.value.message == "you have already completed this study"


def test_a_resume_code_is_read_as_typed_and_depends_on_the_key_and_the_assignment() -> None:
    """Any case, spaces or dashes, O for 0 and I or L for 1; 12 digits of Crockford's base 32
    in three groups; another assignment's token or another key gives another code."""
    code = resume_code("key", "token-1")
    # The same key and token give the same code from one release to the next: a code shown
    # before an upgrade still resumes after it.
    assert code == "9WRK-EGTB-PFE6"
    assert set(code.replace("-", "")) <= set("0123456789ABCDEFGHJKMNPQRSTVWXYZ")
    assert normalise_resume_code(code.lower()) == code
    assert normalise_resume_code(" 7k2q m9xd4rta ") == "7K2Q-M9XD-4RTA"
    assert normalise_resume_code("oOiI-lL00") == "0011-1100"
    assert resume_code("key", "token-2") != code and resume_code("other", "token-1") != code
    assert resume_code("key", "token-1") == code


def test_a_study_takes_its_target_of_participants_who_answered_and_no_more(
    session: Session,
) -> None:
    study = make_study(session, target_participants=2)
    first, second = join(session, study), join(session, study)
    assert join(session, study).created  # nobody answered yet: no place is taken
    for entry in first.assignment.order[:2]:  # two answers of one participant: one place
        answer(session, study, first.assignment, item=entry["item"], answer="human")
    assert join(session, study).created
    entry = second.assignment.order[0]
    answer(session, study, second.assignment, item=entry["item"], answer="machine")
    with pytest.raises(StudyError) as refused:
        join(session, study)
    assert refusal(refused) == (409, "study_full")
    assert len(session.scalars(select(Assignment)).all()) == 4
    assert join(session, study, second.participant).assignment.id == second.assignment.id
    other = make_study(session, name="other", target_participants=1)
    assert join(session, other).created  # the places taken in the first study are its own
    unlimited = make_study(session, name="unlimited")
    assert all(join(session, unlimited).created for _ in range(3))


def test_an_abandoned_place_expires_and_is_given_back_a_completed_one_never(
    session: Session,
) -> None:
    """A participant who answered and left holds their place for `place_expiry_s` after their
    last answer, then no longer: a newcomer takes it. Coming back, they go on where they were
    (and hold a place again); a completed assignment holds its place for good."""
    study = make_study(session, target_participants=1)
    left = join(session, study)
    answer(session, study, left.assignment, item=left.assignment.order[0]["item"], answer="human")
    with pytest.raises(StudyError) as refused:
        join(session, study)
    assert refusal(refused) == (409, "study_full")

    def age_answers(seconds: float) -> None:
        for label in session.scalars(select(Label)):
            label.created_at = utcnow() - timedelta(seconds=seconds)
        session.commit()

    age_answers(PLACE_EXPIRY_S - 60)
    with pytest.raises(StudyError) as refused:
        join(session, study)
    assert refusal(refused) == (409, "study_full")
    age_answers(PLACE_EXPIRY_S + 60)
    newcomer = join(session, study)
    assert newcomer.created
    back = join(session, study, left.participant)
    assert (back.created, back.assignment.id) == (False, left.assignment.id)
    for entry in newcomer.assignment.order:
        answer(session, study, newcomer.assignment, item=entry["item"], answer="machine")
    age_answers(10 * PLACE_EXPIRY_S)
    with pytest.raises(StudyError) as refused:
        join(session, study)
    assert refusal(refused) == (409, "study_full")  # the completed assignment keeps its place


def test_a_caller_who_joins_again_gets_their_own_assignment_not_another_callers(
    session: Session,
) -> None:
    study = make_study(session)
    first, second = join(session, study), join(session, study)
    again = join(session, study, second.participant)
    assert (again.created, again.participant.id) == (False, second.participant.id)
    assert again.assignment.id == second.assignment.id != first.assignment.id


def test_a_recruit_of_another_study_starts_this_one_afresh(session: Session) -> None:
    earlier = make_study(session, name="earlier")
    join(session, earlier, prolific_pid="P9")
    later = make_study(session, name="later")
    joined = join(session, later, prolific_pid="P9")
    assert joined.created is True
    assert joined.assignment.study_id == later.id


def test_a_caller_who_joins_twice_at_once_is_refused_the_second_as_a_conflict(
    session: Session,
) -> None:
    """Two joins of one caller at the same instant both find no assignment; the unique (study,
    participant) refuses the second's insert, answered 409 `conflict` with a word to try again,
    and nothing of the refused join is kept."""
    study = make_study(session)
    caller = join(session, make_study(session, name="other")).participant
    raced: list[int] = []

    def first_join_lands(flushing: Session, *_: Any) -> None:  # the other request's insert
        for new in list(flushing.new):
            if isinstance(new, Assignment) and not raced:
                raced.append(new.participant_id)
                flushing.connection().execute(
                    insert(Assignment).values(
                        study_id=new.study_id,
                        participant_id=new.participant_id,
                        seed=0,
                        order=[],
                        token="first",
                    )  # fmt: skip
                )

    event.listen(session, "before_flush", first_join_lands)
    try:
        with pytest.raises(StudyError) as refused:
            join(session, study, caller)
    finally:
        event.remove(session, "before_flush", first_join_lands)
    assert raced == [caller.id]
    assert refusal(refused) == (409, "conflict")
    assert refused.value.message == "joined twice at once; try again"
    assert session.scalars(select(Assignment.id).where(Assignment.study_id == study.id)).all() == []


def test_a_study_of_one_participant_takes_its_first(session: Session) -> None:
    study = make_study(session, target_participants=1)
    first = join(session, study)
    assert first.created is True
    answer(session, study, first.assignment, item=first.assignment.order[0]["item"], answer="human")
    with pytest.raises(StudyError) as refused:
        join(session, study)
    assert refusal(refused) == (409, "study_full")


# -- the view ---------------------------------------------------------------------------------


def test_the_view_names_clips_by_address_and_tells_what_is_answered_and_next(
    session: Session,
) -> None:
    study = make_study(session, clips=1, completion_code="C0DE", completion_url="https://x.y/c",
                       config={"question": "Who played?"})  # fmt: skip
    joined = join(session, study)
    tokens = {clip.id: clip.token for clip in session.scalars(select(Clip))}
    view = assignment_view(session, study, joined.assignment)
    assert view["assignment"] == joined.assignment.token
    assert (view["question"], view["answers"], view["practice"]) == (
        "Who played?",
        ["human", "machine"],
        None,
    )
    order = joined.assignment.order
    assert [item["item"] for item in view["items"]] == [entry["item"] for entry in order]
    assert [item["clips"] for item in view["items"]] == [
        [f"/clips/{tokens[clip]}.mp4" for clip in entry["clips"]] for entry in order
    ]
    assert (view["next"], view["completion"]) == (0, None)
    answer(session, study, joined.assignment, item=order[1]["item"], answer="human")
    view = assignment_view(session, study, joined.assignment)
    assert [item["answered"] for item in view["items"]] == [False, True, False]
    assert view["next"] == 0  # the first unanswered item, not the number answered
    answer(session, study, joined.assignment, item=order[0]["item"], answer="machine")
    assert assignment_view(session, study, joined.assignment)["next"] == 2
    answer(session, study, joined.assignment, item=order[2]["item"], answer="machine")
    view = assignment_view(session, study, joined.assignment)
    assert view["next"] == 3
    assert view["completion"] == {"code": "C0DE", "redirect": "https://x.y/c"}
    assert joined.assignment.completed_at is not None


def test_the_view_of_a_study_with_practice_says_whether_it_was_played(session: Session) -> None:
    study = make_study(session, practice=True)
    joined = join(session, study)
    assert assignment_view(session, study, joined.assignment)["practice"] == {
        "game": "apple",
        "done": False,
    }
    episode = Episode(game="apple", game_version="1", source=EpisodeSource.HUMAN,
                      status=EpisodeStatus.RUNNING)  # fmt: skip
    session.add(episode)
    session.flush()
    joined.assignment.played_episode_id = episode.id
    session.commit()
    assert assignment_view(session, study, joined.assignment)["practice"]["done"] is False
    episode.status = EpisodeStatus.COMPLETED
    session.commit()
    assert assignment_view(session, study, joined.assignment)["practice"]["done"] is True


def test_a_paired_view_offers_sides_and_shows_two_clips_an_item(session: Session) -> None:
    study = make_study(session, design="paired")
    view = assignment_view(session, study, join(session, study).assignment)
    assert view["answers"] == ["left", "right"]
    assert all(len(item["clips"]) == 2 for item in view["items"])


# -- answers ----------------------------------------------------------------------------------


def test_an_answer_is_stored_once_with_what_it_was_about(session: Session) -> None:
    study = make_study(session)
    assignment = join(session, study).assignment
    entry = assignment.order[2]
    result = answer(session, study, assignment, item=entry["item"], answer="machine",
                    comment="jerky", response_ms=1200, watched_ms=5000)  # fmt: skip
    assert result == {"next": 0, "completion": None}
    label = session.scalars(select(Label)).one()
    stored = (label.assignment_id, label.clip_id, label.clip_right_id, label.position, label.item,
              label.answer, label.comment, label.response_ms, label.watched_ms)  # fmt: skip
    assert stored == (assignment.id, entry["clips"][0], None, 2, entry["item"], Answer.MACHINE,
                      "jerky", 1200, 5000)  # fmt: skip
    with pytest.raises(StudyError) as refused:
        answer(session, study, assignment, item=entry["item"], answer="human")
    assert refusal(refused) == (409, "already_answered")
    assert session.scalars(select(Label.answer)).all() == [Answer.MACHINE]


def test_an_answer_watched_short_of_its_items_length_is_refused_and_nothing_is_stored(
    session: Session,
) -> None:
    """An item plays for its longest clip's frames over their rate, or the study's clip_seconds
    for a clip without a rate. An answer watched more than WATCH_TOLERANCE_MS (250 ms) short of
    that is refused 422 `not_watched`, saying both lengths, and nothing is stored; one within
    it, or one that says nothing of watching, is stored. Another participant's answers are not
    counted as this one's."""
    study = make_study(session, clips=2)
    other = join(session, study).assignment
    mine = join(session, study).assignment
    for entry in other.order[1:]:
        answer(session, study, other, item=entry["item"], answer="human")
    # (frames, fps) of the clip at each position of mine, and how long it plays
    plays = [((90, 30), 3000), ((4, 1), 4000), ((75, None), 5000), ((75, 0), 5000)]
    for position, ((frames, fps), _) in enumerate(plays):
        clip = session.get(Clip, mine.order[position]["clips"][0])
        assert clip is not None
        clip.frames, clip.fps = frames, fps
    session.commit()
    for position, (_, length) in enumerate(plays):
        item = mine.order[position]["item"]
        with pytest.raises(StudyError) as refused:
            answer_item(session, study, mine,
                        AnswerBody(item=item, answer="human", watched_ms=length - 251))  # fmt: skip
        assert refusal(refused) == (422, "not_watched")
        assert refused.value.message == (
            f"the clip was watched {length - 251} ms of {length} ms: "
            "answer once it has played to its end"
        )
        session.refresh(study)  # the refusal rolled back (a request would end here)
        session.refresh(mine)
        stored = select(Label.id).where(Label.assignment_id == mine.id, Label.position == position)
        assert session.scalar(stored) is None
        result = answer(session, study, mine, item=item, answer="human", watched_ms=length - 250)
        assert result == {"next": position + 1, "completion": None}
    result = answer(session, study, mine, item=mine.order[4]["item"], answer="machine")
    assert result["next"] == 5
    paired = make_study(session, name="paired", design="paired")
    entry = join(session, paired).assignment.order[0]
    assignment = session.scalars(select(Assignment).where(Assignment.study_id == paired.id)).one()
    for clip_id, frames in zip(entry["clips"], (90, 120), strict=True):
        clip = session.get(Clip, clip_id)
        assert clip is not None
        clip.frames, clip.fps = frames, 30
    session.commit()
    with pytest.raises(StudyError) as refused:
        answer(session, paired, assignment, item=entry["item"], answer="left", watched_ms=3749)
    assert "3749 ms of 4000 ms" in refused.value.message  # the longer of the two clips
    session.refresh(paired)
    session.refresh(assignment)
    answer(session, paired, assignment, item=entry["item"], answer="left", watched_ms=3750)
    assert (
        session.scalar(select(Label.watched_ms).where(Label.assignment_id == assignment.id)) == 3750
    )


def test_the_completion_code_comes_with_the_last_answer_and_not_one_before(
    session: Session,
) -> None:
    study = make_study(session, clips=2, check="machine", completion_code="C0DE",
                       completion_url="https://x.y/c")  # fmt: skip
    assignment = join(session, study).assignment
    order = list(assignment.order)
    assert len(order) == 7
    for entry in order[:-1]:  # every item but the last: no code, not completed
        result = answer(session, study, assignment, item=entry["item"], answer="human")
        assert result["completion"] is None
        assert assignment_view(session, study, assignment)["completion"] is None
        assert assignment.completed_at is None
    result = answer(session, study, assignment, item=order[-1]["item"], answer="machine")
    expected = {"code": "C0DE", "redirect": "https://x.y/c"}
    assert result == {"next": 7, "completion": expected}
    assert assignment_view(session, study, assignment)["completion"] == expected
    assert assignment.completed_at is not None


def test_an_answer_is_refused_for_a_foreign_item_a_wrong_word_or_a_closed_study(
    session: Session,
) -> None:
    study = make_study(session)
    mine, theirs = join(session, study).assignment, join(session, study).assignment
    with pytest.raises(StudyError) as refused:
        answer(session, study, mine, item=theirs.order[0]["item"], answer="human")
    assert refusal(refused) == (404, "no_such_item")
    with pytest.raises(StudyError) as refused:
        answer(session, study, mine, item=mine.order[0]["item"], answer="left")
    assert refusal(refused) == (422, "validation_error")
    assert "one of ['human', 'machine']" in str(refused.value)
    study.status = StudyStatus.CLOSED
    session.commit()
    with pytest.raises(StudyError) as refused:
        answer(session, study, mine, item=mine.order[0]["item"], answer="human")
    assert refusal(refused) == (409, "study_not_open")
    assert session.scalar(select(Label.id)) is None


def test_a_paired_answer_is_stored_as_whether_the_left_clip_was_called_human(
    session: Session,
) -> None:
    study = make_study(session, design="paired")
    assignment = join(session, study).assignment
    first, second = assignment.order[0], assignment.order[1]
    answer(session, study, assignment, item=first["item"], answer="left")
    answer(session, study, assignment, item=second["item"], answer="right")
    with pytest.raises(StudyError):
        answer(session, study, assignment, item=assignment.order[2]["item"], answer="human")
    labels = session.scalars(select(Label).order_by(Label.position)).all()
    assert [(label.clip_id, label.clip_right_id) for label in labels] == [
        tuple(first["clips"]),
        tuple(second["clips"]),
    ]
    assert [label.answer for label in labels] == [Answer.HUMAN, Answer.MACHINE]
    assert [shown_answer(study, label.answer) for label in labels] == ["left", "right"]
    single = make_study(session, name="single")
    for word in ("human", "machine"):
        assert shown_answer(single, stored_answer(single, word)) == word
    assert stored_answer(study, "left") == Answer.HUMAN
    assert stored_answer(study, "right") == Answer.MACHINE


# -- who may see a clip -----------------------------------------------------------------------


def test_a_participant_may_fetch_the_clips_of_their_own_assignment_only(session: Session) -> None:
    study = make_study(session, design="paired", config={"items_per_source": 1})
    me, them = join(session, study), join(session, study)
    mine = {clip for entry in me.assignment.order for clip in entry["clips"]}
    every_clip = session.scalars(select(Clip).where(Clip.study_id == study.id)).all()
    for clip in every_clip:
        assert (clip.token in participant_clips(session, me.participant.id)) == (clip.id in mine)
    assert any(clip.id not in mine for clip in every_clip)
    assert len(mine) >= 3  # both clips of a paired item
    other = make_study(session, name="other")
    for clip in session.scalars(select(Clip).where(Clip.study_id == other.id)):
        assert clip.token not in participant_clips(session, me.participant.id)
    assert them.participant.id != me.participant.id


def request_of(authorization: str | None = None, participant_id: int | None = None) -> Request:
    headers = [] if authorization is None else [(b"authorization", authorization.encode())]
    cookie = {} if participant_id is None else {"participant_id": participant_id}
    return Request({"type": "http", "headers": headers, "session": cookie})


def test_the_clip_route_knows_the_participant_by_bearer_token_or_cookie(session: Session) -> None:
    study = make_study(session, config={"items_per_source": 1})
    me, them = join(session, study), join(session, study)
    assert me.token is not None and them.token is not None
    mine = session.get_one(Clip, me.assignment.order[0]["clips"][0])
    assert mine.id not in {clip for entry in them.assignment.order for clip in entry["clips"]}
    admitted = [
        request_of(f"Bearer {me.token}"),
        request_of(f"bearer  {me.token} "),
        request_of(participant_id=me.participant.id),
        request_of("Bearer ", participant_id=me.participant.id),  # no token: the cookie counts
    ]
    refused = [
        request_of(),
        request_of(f"Bearer {them.token}"),
        request_of(f"Bearer {me.token}x"),
        request_of(f"Basic {me.token}"),
        request_of(participant_id=them.participant.id),
        request_of(f"Bearer {them.token}", participant_id=me.participant.id),  # the token wins
    ]
    assert [mine.token in caller_clips(request, session) for request in admitted] == [True] * 4
    assert [mine.token in caller_clips(request, session) for request in refused] == [False] * 6


def test_the_caller_is_the_participant_of_the_bearer_token_else_of_the_cookie(
    session: Session,
) -> None:
    study = make_study(session)
    me, them = join(session, study), join(session, study)
    assert me.token is not None and them.token is not None
    found = {
        "token": study_routes.caller(request_of(f"Bearer {me.token}"), session),
        "cookie": study_routes.caller(request_of(participant_id=me.participant.id), session),
        "token over cookie": study_routes.caller(
            request_of(f"Bearer {them.token}", participant_id=me.participant.id), session
        ),
    }
    assert {name: participant.id for name, participant in found.items() if participant} == {
        "token": me.participant.id,
        "cookie": me.participant.id,
        "token over cookie": them.participant.id,
    }
    assert study_routes.caller(request_of(), session) is None
    assert study_routes.caller(request_of(f"Bearer {me.token}x"), session) is None
    assert study_routes.caller(request_of(participant_id=10**9), session) is None


def test_the_view_marks_an_assignment_whose_items_are_all_answered_completed(
    session: Session,
) -> None:
    study = make_study(session, clips=1)
    joined = join(session, study)
    for entry in joined.assignment.order:
        answer(session, study, joined.assignment, item=entry["item"], answer="human")
    joined.assignment.completed_at = None  # as an assignment answered before completion was kept
    session.commit()
    assignment_view(session, study, joined.assignment)
    session.commit()
    session.expire_all()
    assert session.get_one(Assignment, joined.assignment.id).completed_at is not None


def test_the_practice_game_belongs_to_the_callers_open_assignment_of_that_game(
    session: Session,
) -> None:
    study = make_study(session, practice=True)
    joined = join(session, study)
    me, token = joined.participant.id, joined.assignment.token
    assert practice_assignment(session, me, token, "apple") == joined.assignment.id
    with pytest.raises(ProtocolError) as wrong:
        practice_assignment(session, me, token, "racer")
    assert wrong.value.code == "wrong_game" and "/ws/play/apple" in str(wrong.value)
    stranger = join(session, study).participant.id
    for caller, asked in ((stranger, token), (me, "no-such-token")):
        with pytest.raises(ProtocolError) as refused:
            practice_assignment(session, caller, asked, "apple")
        assert refused.value.code == "unknown_assignment"
    study.status = StudyStatus.CLOSED
    session.commit()
    with pytest.raises(ProtocolError) as refused:
        practice_assignment(session, me, token, "apple")
    assert refused.value.code == "unknown_assignment"
    plain = make_study(session, name="plain")
    plain_joined = join(session, plain, joined.participant)
    with pytest.raises(ProtocolError) as refused:
        practice_assignment(session, me, plain_joined.assignment.token, "apple")
    assert refused.value.code == "unknown_assignment"


# -- reading the answers back ------------------------------------------------------------------


def answer_all(session: Session, study: Study, assignment: Assignment, choose: Any) -> None:
    kinds = source_of(session, study)
    for entry in assignment.order:
        sources = [kinds[clip] for clip in entry["clips"]]
        answer(session, study, assignment, item=entry["item"], answer=choose(sources, entry),
               response_ms=700)  # fmt: skip


def test_single_answers_read_back_as_hits_false_alarms_and_checks(session: Session) -> None:
    study = make_study(session, check="machine")
    careful, careless = join(session, study, prolific_pid="P1"), join(session, study)

    def truthful(sources: list[StudySource], entry: dict[str, Any]) -> str:
        return "human" if sources[0].source == EpisodeSource.HUMAN else "machine"

    answer_all(session, study, careful.assignment, truthful)
    answer_all(session, study, careless.assignment, lambda sources, entry: "human")
    rows = label_rows(session, study)
    assert len(rows) == 2 * 7
    assert [row.participant for row in rows] == sorted(row.participant for row in rows)
    for row in rows:
        assignment = careful.assignment if row.participant == careful.participant.id else (
            careless.assignment)  # fmt: skip
        entry = assignment.order[row.position]
        assert row.item == entry["item"] and row.assignment == assignment.token
        assert row.right is None and row.human_side is None and row.machine is row.left
        assert row.check == entry["check"]
        assert row.judged_human == (row.answer == "human")
        assert row.response_ms == 700
    checks = [row for row in rows if row.check is not None]
    assert [row.passed_check for row in checks] == [True, False]
    assert all(row.passed_check is None for row in rows if row.check is None)
    first, second = participant_rows(session, study, rows)
    assert (first.participant, first.prolific_pid, first.answers) == (
        careful.participant.id,
        "P1",
        7,
    )
    assert (first.hit_rate, first.false_alarm_rate) == (1.0, 0.0)
    assert (first.excluded, first.exclusion_reason, first.checks_passed, first.checks) == (
        False, "", 1, 1)  # fmt: skip
    assert (second.hit_rate, second.false_alarm_rate) == (1.0, 1.0)
    assert (second.excluded, second.exclusion_reason, second.checks_passed) == (
        True, "failed 1 of 1 attention checks", 0)  # fmt: skip
    assert first.d_prime > 1 > second.d_prime
    assert first.completed_at is not None


def test_paired_answers_read_back_as_the_side_picked_against_the_humans_side(
    session: Session,
) -> None:
    study = make_study(session, design="paired", check="machine")
    picker = join(session, study)

    def human_side(sources: list[StudySource]) -> str:
        return "left" if sources[0].source == EpisodeSource.HUMAN else "right"

    # Right on every judged item but the first, and on the check.
    wrong_item = next(entry["item"] for entry in picker.assignment.order if not entry["check"])

    def choose(sources: list[StudySource], entry: dict[str, Any]) -> str:
        side = human_side(sources)
        if entry["item"] == wrong_item:
            return "right" if side == "left" else "left"
        return side

    answer_all(session, study, picker.assignment, choose)
    rows = label_rows(session, study)
    assert len(rows) == 5
    for row in rows:
        assert row.right is not None
        sides = {row.left.source.source.value: "left", row.right.source.source.value: "right"}
        assert row.human_side == sides["human"]
        assert row.machine.source.source != EpisodeSource.HUMAN
        assert row.judged_human == (row.item == wrong_item)  # the machine was picked as human
        assert row.passed_check is (None if row.check is None else True)
    (person,) = participant_rows(session, study, rows)
    judged = [row for row in rows if row.check is None]
    lefts = sum(row.human_side == "left" for row in judged)
    rights = len(judged) - lefts
    wrong = next(row for row in rows if row.item == wrong_item)
    nan = float("nan")
    if wrong.human_side == "left":  # a miss: the human was left, "right" was answered
        expected = ((lefts - 1) / lefts, 0.0 if rights else nan)
    else:  # a false alarm: the human was right, "left" was answered
        expected = (1.0 if lefts else nan, 1 / rights)
    got = (person.hit_rate, person.false_alarm_rate)
    assert got == pytest.approx(expected, nan_ok=True)
    assert (person.excluded, person.checks_passed, person.checks) == (False, 1, 1)


def test_every_field_of_an_answer_reads_back_in_order_of_participant_and_position(
    session: Session,
) -> None:
    study = make_study(session)
    first = join(session, study, prolific_pid="P1", study_id="S1", session_id="X1")
    second = join(session, study)
    clips = {clip.id: clip for clip in session.scalars(select(Clip))}
    for clip in clips.values():  # each clip cut from an episode of its own
        episode = Episode(game="apple", game_version="1", source=EpisodeSource.BOT,
                          status=EpisodeStatus.COMPLETED)  # fmt: skip
        session.add(episode)
        session.flush()
        clip.episode_id = episode.id
    session.commit()
    for joined, comment in ((second, "too smooth"), (first, "")):
        for entry in reversed(joined.assignment.order):  # answered last item first
            answer(session, study, joined.assignment, item=entry["item"], answer="human",
                   comment=comment, response_ms=700, watched_ms=5000)  # fmt: skip
    rows = label_rows(session, study)
    by_participant = [(row.participant, row.position) for row in rows]
    assert by_participant == sorted(by_participant)
    assert {row.participant for row in rows} == {first.participant.id, second.participant.id}
    for row in rows:
        joined = first if row.participant == first.participant.id else second
        (clip_id,) = joined.assignment.order[row.position]["clips"]
        clip = clips[clip_id]
        assert (row.left.token, row.left.episode_id) == (clip.token, clip.episode_id)
        assert row.left.episode_id is not None
        assert row.comment == ("" if joined is first else "too smooth")
        assert (row.response_ms, row.watched_ms) == (700, 5000)
        assert row.answered_at is not None
    people = participant_rows(session, study, rows)
    assert [person.participant for person in people] == [
        first.participant.id,
        second.participant.id,
    ]  # in the order they joined
    assert [person.started_at for person in people] == [
        first.assignment.created_at,
        second.assignment.created_at,
    ]
    recruited = [(person.prolific_pid, person.prolific_study_id, person.prolific_session_id)
                 for person in people]  # fmt: skip
    assert recruited == [("P1", "S1", "X1"), (None, None, None)]  # participants.csv's last columns
    # Everyone said "human": every machine a false alarm, a liberal criterion (c < 0).
    assert all(person.false_alarm_rate == 1.0 and person.criterion < 0 for person in people)
    # A participant none of whose answers are given has a row of no answers; rates with no
    # items to count over are undefined, not a division by zero.
    humans_only = [row for row in rows if row.left.source.source == EpisodeSource.HUMAN]
    mine_only = [row for row in humans_only if row.participant == first.participant.id]
    me, them = participant_rows(session, study, mine_only)
    assert (me.answers, me.hit_rate) == (len(mine_only), 1.0)
    assert math.isnan(me.false_alarm_rate)
    assert (them.answers, math.isnan(them.hit_rate), math.isnan(them.false_alarm_rate)) == (
        0,
        True,
        True,
    )


def test_the_humanness_ratio_is_a_sources_rate_over_the_human_rate(session: Session) -> None:
    """Of four clips each, the human ones are called human twice (0.5), the policy's once
    (0.25), the bot's never: ratios 1, 0.5 and 0, in the results and in summary.csv."""
    study = make_study(session, clips=4)
    called_human = {"Human": 2, "Policy": 1, "Bot": 0}
    seen: Counter[str] = Counter()

    def choose(sources: list[StudySource], entry: dict[str, Any]) -> str:
        name = sources[0].name
        seen[name] += 1
        return "human" if seen[name] <= called_human[name] else "machine"

    answer_all(session, study, join(session, study).assignment, choose)
    results = {result.source.name: result for result in study_results(session, study)["sources"]}
    assert {name: result.rate for name, result in results.items()} == {
        "Human": 0.5, "Policy": 0.25, "Bot": 0.0}  # fmt: skip
    assert {name: result.humanness_ratio for name, result in results.items()} == {
        "Human": 1.0, "Policy": 0.5, "Bot": 0.0}  # fmt: skip
    study.status = StudyStatus.CLOSED
    session.commit()
    summary = csv.DictReader(io.StringIO(export_csv(session, study, "summary", None)))
    assert {row["source_label"]: row["humanness_ratio"] for row in summary} == {
        "Human": "1", "Policy": "0.5", "Bot": "0"}  # fmt: skip


def test_a_paired_studys_labels_csv_gives_each_side_its_own_clips_source(
    session: Session,
) -> None:
    study = make_study(session, design="paired", clips=2)
    policy = Policy(name="student", game="apple", algorithm="bc", path="policies/student.pt")
    session.add(policy)
    session.flush()
    study.sources[1].policy_id = policy.id
    clips = {clip.token: clip for clip in session.scalars(select(Clip))}
    for clip in clips.values():  # each clip cut from an episode of its own
        episode = Episode(game="apple", game_version="1", source=EpisodeSource.BOT,
                          status=EpisodeStatus.COMPLETED)  # fmt: skip
        session.add(episode)
        session.flush()
        clip.episode_id = episode.id
    session.commit()
    for _ in range(2):
        answer_all(session, study, join(session, study).assignment, lambda sources, entry: "left")
    study.status = StudyStatus.CLOSED
    session.commit()
    sources = {source.id: source for source in study.sources}

    def described(token: str) -> tuple[str, str, str, str]:
        source = sources[clips[token].source_id]
        policy_id = "" if source.policy_id is None else str(source.policy_id)
        return source.name, source.source.value, policy_id, str(clips[token].episode_id)

    rows = list(csv.DictReader(io.StringIO(export_csv(session, study, "labels", None))))
    assert len(rows) == 2 * 4
    sides = Counter()
    for row in rows:
        left = (row["source_label"], row["source_kind"], row["policy_id"], row["episode_id"])
        right = (row["source_label_right"], row["source_kind_right"], row["policy_id_right"],
                 row["episode_id_right"])  # fmt: skip
        assert left == described(row["clip"])
        assert right == described(row["clip_right"])
        assert sorted([left[1], right[1]]).count("human") == 1  # the two sides differ
        sides["left" if left[1] == "human" else "right"] += 1
    assert sides["left"] and sides["right"]  # the human clip on either side
    assert any(row["policy_id_right"] for row in rows) and any(row["policy_id"] for row in rows)


def test_paired_false_alarms_count_left_picks_when_the_human_was_right(session: Session) -> None:
    study = make_study(session, design="paired", clips=3)
    pickers = [join(session, study) for _ in range(3)]
    for picker in pickers:
        answer_all(session, study, picker.assignment, lambda sources, entry: "left")
    rows = label_rows(session, study)
    people = participant_rows(session, study, rows)
    sides = Counter(row.human_side for row in rows)
    assert sides["left"] and sides["right"], sides  # both sides occur among the items
    for person in people:
        mine = [row for row in rows if row.participant == person.participant]
        lefts = sum(row.human_side == "left" for row in mine)
        rights = len(mine) - lefts
        assert person.hit_rate == pytest.approx(1.0 if lefts else math.nan, nan_ok=True)
        assert person.false_alarm_rate == pytest.approx(1.0 if rights else math.nan, nan_ok=True)
    only_lefts = [row for row in rows if row.human_side == "left"]
    for person in participant_rows(session, study, only_lefts):
        assert math.isnan(person.false_alarm_rate)
    only_rights = [row for row in rows if row.human_side == "right"]
    for person in participant_rows(session, study, only_rights):
        assert math.isnan(person.hit_rate)


def test_a_study_without_a_question_asks_none(session: Session) -> None:
    study = make_study(session)
    assert assignment_view(session, study, join(session, study).assignment)["question"] == ""
