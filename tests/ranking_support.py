"""Helpers of the ranking, leaderboard and plan tests: made-up panels answering opened studies.

`panel_answers(engine, slug, worths, participants, seed)` joins `participants` people to the
open study `slug` and answers every item of theirs through `app.study.assignments` (the same
calls as the answer route): in a paired study a pair's machine clip is picked as the human's
with the Bradley–Terry chance 1 / (1 + e^−(θ_machine − θ_human)) of the planted log-worths
`worths` (by source label, the human sources' 0); in a single study a clip is called human
with the chance `worths[label]` itself. Attention items get their known answer.
"""

from __future__ import annotations

import hashlib
import math
import random
import secrets

from sqlalchemy import Engine, select

from app.db import make_session_factory
from app.models import Clip, EpisodeSource, Study
from app.study.assignments import AnswerBody, JoinRequest, answer_item, join_study


def panel_answers(
    engine: Engine, slug: str, worths: dict[str, float], participants: int, seed: int
) -> None:
    rng = random.Random(seed)
    with make_session_factory(engine)() as session:
        study = session.scalars(select(Study).where(Study.name == slug)).one()
        sources = {
            clip.id: source
            for source in study.sources
            for clip in session.scalars(select(Clip).where(Clip.source_id == source.id))
        }
        for _ in range(participants):
            token = secrets.token_urlsafe(16)
            joined = join_study(
                session,
                study,
                None,
                JoinRequest(consent=True),
                token,
                hashlib.sha256(token.encode()).hexdigest(),
                place_expiry_s=3600,
            )
            session.flush()
            for entry in joined.assignment.order:
                shown = [sources[clip_id] for clip_id in entry["clips"]]
                if entry.get("check"):
                    answer = entry["check"]
                elif study.design == "paired":
                    human = 0 if shown[0].source == EpisodeSource.HUMAN else 1
                    machine = shown[1 - human]
                    theta = worths[machine.name] - worths[shown[human].name]
                    picked = rng.random() < 1 / (1 + math.exp(-theta))
                    side = 1 - human if picked else human
                    answer = ("left", "right")[side]
                else:
                    answer = "human" if rng.random() < worths[shown[0].name] else "machine"
                answer_item(
                    session, study, joined.assignment, AnswerBody(item=entry["item"], answer=answer)
                )
            session.commit()
