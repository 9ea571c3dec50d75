"""Studies on the experimenter side: define one, list it, describe it (opening and closing it:
`app.study.opening`).

- `StudyCreate`: the body of `POST /api/studies` and of `humanlike studies create --file`.
  Sources are `{"label", "kind": "human"|"bot"|"policy", "demos" | "bot" | "policy",
  "attention"}`; `attention` ("human" or "machine") makes the source's items attention checks
  with that known answer. `plan` (`app.study.planning.PlanInputs`, optional: its defaults
  otherwise) is the difference the study is powered to detect.
- `create_study(session, spec, user_id)`: the draft study (refusals are `StudyError`s), with its
  sample-size plan (`app.study.planning.plan_study`) kept in `Study.plan`.
- Opening and closing a study: `app.study.opening` (`advance_open`, `close_study`).
- `list_studies`, `study_dict(session, study)`: counts only while open; the
  sources and what each got after close (an unblinding, audit-logged by the caller).
- Ownership: `get_study` and `list_studies` given a user find only the studies that user may
  see: an experimenter their own (`created_by_id`), an admin all; another's study is
  `no_such_study`. The command line passes no user and sees all.
- `TEMPLATES`: the paper's three studies (Apple, Gopher, racer), policy ids left to fill.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)
from sqlalchemy import ColumnElement, func, select, true
from sqlalchemy.orm import Session

from app.demos import DemoSelection
from app.jobs.kinds import JobParamsError
from app.models import (
    Assignment,
    AuditLog,
    EpisodeSource,
    Label,
    Policy,
    Role,
    Study,
    StudySource,
    StudyStatus,
    User,
)
from app.study.errors import StudyError
from app.study.opening import clips_by_source, open_progress
from app.study.planning import PlanError, PlanInputs, plan_study, study_query
from games import GAMES, no_such_game

SLUG_PATTERN = r"^[a-z0-9][a-z0-9-]{0,62}$"
PROLIFIC_COMPLETE_URL = "https://app.prolific.com/submissions/complete?cc={code}"
SINGLE_QUESTION = "Was this clip played by a human or by a machine?"
PAIRED_QUESTION = "One of these two clips was played by a human. Which one?"


class SourceSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: str = Field(min_length=1, max_length=128)
    """The experimenter's name for the source; never sent to a participant."""
    kind: Literal["human", "bot", "policy"]
    demos: DemoSelection | None = None
    """The recorded episodes clips are cut from (human sources; default `{"source": "human"}`)."""
    policy: int | None = Field(default=None, ge=1, le=2**31 - 1)
    bot: str | None = Field(default=None, max_length=64)
    attention: Literal["human", "machine"] | None = None
    """An attention-check source: its items have this known answer."""

    @model_validator(mode="after")
    def _reference(self) -> SourceSpec:
        if self.kind == "policy" and self.policy is None:
            raise ValueError("A policy source needs `policy`, the id of a trained policy.")
        if self.kind == "bot" and not self.bot:
            raise ValueError("A bot source needs `bot`, the name of a scripted player.")
        if self.kind != "policy" and self.policy is not None:
            raise ValueError("`policy` is only for a policy source.")
        if self.kind != "bot" and self.bot is not None:
            raise ValueError("`bot` is only for a bot source.")
        return self


class StudyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    slug: str
    """The study's name in its address (`/s/SLUG`): `SLUG_PATTERN`."""
    title: str = Field(default="", max_length=200)
    game: str
    design: Literal["single", "paired"] = "single"
    clip_seconds: float = Field(default=15.0, gt=0, le=120)
    clips_per_source: int = Field(default=2, ge=1, le=100)
    items_per_source: int | None = Field(default=None, ge=1, le=100)
    """How many of each source's clips one participant judges (default: all of them)."""
    practice: bool = False
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    target_participants: int | None = Field(default=None, ge=1, le=100_000)
    completion_code: str | None = Field(default=None, min_length=1, max_length=64)
    completion_url: str | None = Field(default=None, max_length=1024)
    return_url: str | None = Field(default=None, max_length=1024)
    """Where a newcomer to a full study is sent back to the recruiter (a web address that
    completes nothing: never the completion URL, which would pay them)."""
    consent_text: str = Field(default="", max_length=20_000)
    instructions: str = Field(default="", max_length=20_000)
    question: str | None = Field(default=None, max_length=500)
    description: str = Field(default="", max_length=20_000)
    sources: list[SourceSpec] = Field(min_length=1, max_length=20)
    plan: PlanInputs | None = None
    """The difference in judged-human rate the study is planned to detect (defaults: 0.2 from a
    reference rate of 0.5, 80 % power, α = 0.05)."""

    @field_validator("slug")
    @classmethod
    def _plain_slug(cls, value: str) -> str:
        if not re.match(SLUG_PATTERN, value):
            raise ValueError(
                "The slug may hold only lower-case letters (a-z), digits and hyphens, starting "
                "with a letter or a digit, at most 63 characters (e.g. apple-pilot)."
            )
        return value

    @field_validator("game")
    @classmethod
    def _known_game(cls, value: str) -> str:
        if value not in GAMES:
            raise ValueError(no_such_game(value))
        return value

    @field_validator("completion_url", "return_url")
    @classmethod
    def _web_address(cls, value: str | None, info: ValidationInfo) -> str | None:
        if value is not None and not re.match(r"^https?://[^\s]+$", value):
            what = "completion" if info.field_name == "completion_url" else "return"
            raise ValueError(f"The {what} address must be a web address (http:// or https://).")
        return value

    @field_validator("completion_code")
    @classmethod
    def _plain_code(cls, value: str | None) -> str | None:
        if value is not None and not re.match(r"^[A-Za-z0-9_-]+$", value):
            raise ValueError("The completion code may hold only letters, digits, - and _.")
        return value

    @model_validator(mode="after")
    def _sources(self) -> StudyCreate:
        labels = [source.label for source in self.sources]
        if len(set(labels)) != len(labels):
            raise ValueError("Two sources have the same label: give each its own.")
        judged = [source for source in self.sources if source.attention is None]
        if not judged:
            raise ValueError("Every source is an attention check: at least one must be judged.")
        if self.design == "paired":
            if not any(source.kind == "human" for source in judged):
                raise ValueError("A paired study needs a human source.")
            if not any(source.kind != "human" for source in judged):
                raise ValueError("A paired study needs a machine source (a bot or a policy).")
        if self.items_per_source is not None and self.items_per_source > self.clips_per_source:
            raise ValueError("items_per_source may be at most clips_per_source.")
        return self


def _check_references(session: Session, spec: StudyCreate) -> None:
    game = GAMES[spec.game]
    for index, source in enumerate(spec.sources):
        where = f"sources.{index}"
        if source.kind == "bot" and source.bot not in game.bots:
            raise JobParamsError(
                f"{where}.bot: {spec.game} has no bot {source.bot!r}",
                [(f"{where}.bot", f"one of {sorted(game.bots)}")],
            )
        if source.kind == "policy":
            policy = session.get(Policy, source.policy)
            if policy is None:
                raise JobParamsError(
                    f"{where}.policy: no policy {source.policy}",
                    [(f"{where}.policy", "no such policy")],
                )
            if policy.game != spec.game:
                raise JobParamsError(
                    f"{where}.policy: policy {source.policy} plays {policy.game}",
                    [(f"{where}.policy", f"plays {policy.game}, not {spec.game}")],
                )


def create_study(session: Session, spec: StudyCreate, user_id: int | None) -> Study:
    """The draft study (the caller commits). `StudyError` 409 `slug_taken`; `JobParamsError`
    for a bot or policy that does not exist or plays another game."""
    if session.scalar(select(Study.id).where(Study.name == spec.slug)) is not None:
        raise StudyError(409, "slug_taken", f"there is already a study {spec.slug!r}")
    _check_references(session, spec)
    code = spec.completion_code
    url = spec.completion_url or (PROLIFIC_COMPLETE_URL.format(code=code) if code else None)
    question = spec.question or (PAIRED_QUESTION if spec.design == "paired" else SINGLE_QUESTION)
    study = Study(
        name=spec.slug,
        title=spec.title or spec.slug,
        game=spec.game,
        description=spec.description,
        design=spec.design,
        clip_seconds=spec.clip_seconds,
        clips_per_source=spec.clips_per_source,
        seed=spec.seed,
        practice=spec.practice,
        target_participants=spec.target_participants,
        completion_code=code,
        completion_url=url,
        consent_text=spec.consent_text,
        instructions=spec.instructions,
        config={
            "question": question,
            "items_per_source": spec.items_per_source,
            "return_url": spec.return_url,
            "jobs": {},
        },
        created_by_id=user_id,
    )
    for source in spec.sources:
        selection: dict[str, Any] = {}
        if source.kind == "human":
            demos = source.demos or DemoSelection(source=["human"])
            selection = demos.model_dump(mode="json", exclude_defaults=True)
            selection["source"] = ["human"]
        elif source.demos is not None:
            selection = source.demos.model_dump(mode="json", exclude_defaults=True)
        study.sources.append(
            StudySource(
                name=source.label,
                source=EpisodeSource(source.kind),
                policy_id=source.policy,
                bot_name=source.bot,
                selection=selection,
                attention_answer=source.attention,
            )
        )
    try:
        study.plan = plan_study(study_query(study, spec.plan))
    except PlanError as error:
        where = f"plan.{error.field}"
        raise JobParamsError(f"{where}: {error}", [(where, str(error))]) from None
    session.add(study)
    session.flush()
    return study


def _visible_to(user: User | None) -> ColumnElement[bool]:
    """Which studies `user` may see: an experimenter, the studies they created; an admin, and
    the command line (`user` None: whoever runs it holds the database), every study."""
    if user is None or user.role == Role.ADMIN:
        return true()
    return Study.created_by_id == user.id


def get_study(session: Session, slug: str, user: User | None = None) -> Study:
    """The study `slug`, if `user` may see it (`_visible_to`). Another experimenter's study is
    refused as one that does not exist (404 `no_such_study`), so a slug tells nothing."""
    study = session.scalar(select(Study).where(Study.name == slug, _visible_to(user)))
    if study is None:
        raise StudyError(404, "no_such_study", f"no study {slug[:64]!r}")
    return study


def list_studies(session: Session, user: User | None = None) -> list[Study]:
    """The studies `user` may see (`_visible_to`), the newest first."""
    return list(
        session.scalars(
            select(Study)
            .where(_visible_to(user))
            .order_by(Study.created_at.desc(), Study.id.desc())
        )
    )


# -- descriptions -----------------------------------------------------------------------------


def counts(session: Session, study: Study) -> dict[str, int]:
    participants = session.scalar(
        select(func.count()).select_from(Assignment).where(Assignment.study_id == study.id)
    )
    completed = session.scalar(
        select(func.count())
        .select_from(Assignment)
        .where(Assignment.study_id == study.id, Assignment.completed_at.is_not(None))
    )
    answers = session.scalar(
        select(func.count())
        .select_from(Label)
        .join(Assignment, Label.assignment_id == Assignment.id)
        .where(Assignment.study_id == study.id)
    )
    return {
        "participants": participants or 0,
        "completed": completed or 0,
        "answers": answers or 0,
    }


def source_dict(source: StudySource, clip_count: int | None = None) -> dict[str, Any]:
    described: dict[str, Any] = {
        "label": source.name,
        "kind": source.source.value,
        "policy": source.policy_id,
        "bot": source.bot_name,
        "attention": source.attention_answer,
        "episodes": len(source.episode_ids or []),
    }
    if source.selection:
        described["demos"] = source.selection
    if clip_count is not None:
        described["clips"] = clip_count
    return described


def study_dict(session: Session, study: Study) -> dict[str, Any]:
    """A study as staff see it: while it is open, counts only (no source, no clip)."""
    described: dict[str, Any] = {
        "slug": study.name,
        "title": study.title,
        "game": study.game,
        "design": study.design,
        "status": study.status.value,
        "clip_seconds": study.clip_seconds,
        "clips_per_source": study.clips_per_source,
        "items_per_source": (study.config or {}).get("items_per_source"),
        "practice": study.practice,
        "seed": study.seed,
        "target_participants": study.target_participants,
        "completion_code": study.completion_code,
        "completion_url": study.completion_url,
        "return_url": (study.config or {}).get("return_url"),
        "question": (study.config or {}).get("question"),
        "url": f"/s/{study.name}",
        "created_at": study.created_at.isoformat(),
        "opened_at": study.opened_at.isoformat() if study.opened_at else None,
        "closed_at": study.closed_at.isoformat() if study.closed_at else None,
        "counts": counts(session, study),
        "plan": study.plan,
    }
    if study.status == StudyStatus.DRAFT:
        described["sources"] = [source_dict(source) for source in study.sources]
        described["opening"] = open_progress(session, study)
    elif study.status == StudyStatus.CLOSED:
        clips = clips_by_source(session, study)
        described["sources"] = [
            source_dict(source, len(clips.get(source.id, []))) for source in study.sources
        ]
    return described


def audit(session: Session, user_id: int | None, action: str, study: Study, **detail: Any) -> None:
    session.add(AuditLog(user_id=user_id, action=action, target=study.name, detail=detail))


def sources_in_order(study: Study) -> Sequence[StudySource]:
    return list(study.sources)


# -- templates: the paper's three studies -----------------------------------------------------


def _template(slug: str, game: str, policies: list[tuple[str, str]]) -> dict[str, Any]:
    sources: list[dict[str, Any]] = [
        {"label": "Human", "kind": "human", "demos": {"source": "human"}}
    ]
    sources += [{"label": label, "kind": "policy", "policy": None, "role": role} for label, role
                in policies]  # fmt: skip
    return {
        "slug": slug,
        "title": f"Human or machine? ({game})",
        "game": game,
        "design": "single",
        "clip_seconds": 15,
        "clips_per_source": 2,
        "practice": True,
        "seed": 7,
        "target_participants": 50,
        "completion_code": "",
        "sources": sources,
    }


TEMPLATES: dict[str, dict[str, Any]] = {
    "apple": _template(
        "apple-study",
        "apple",
        [("DQN teacher", "teacher"), ("Imitation", "imitation"), ("Hybrid", "hybrid")],
    ),
    "gopher": _template(
        "gopher-study",
        "gopher",
        [("DQN teacher", "teacher"), ("Imitation", "imitation"), ("Hybrid", "hybrid")],
    ),
    "racer": _template(
        "racer-study",
        "racer",
        [("DDPG teacher", "teacher"), ("GAIL", "imitation"), ("Hybrid GAIL", "hybrid")],
    ),
}
"""The paper's studies: Human against the teacher, the imitation learner and the hybrid. An
experimenter fills each policy source's `policy` (and the completion code), drops `role`."""


def from_template(name: str, policies: dict[str, int], **overrides: Any) -> dict[str, Any]:
    """A template filled in: `policies` maps a role (teacher, imitation, hybrid) to a policy id."""
    template = TEMPLATES[name]
    sources = []
    for source in template["sources"]:
        source = dict(source)
        role = source.pop("role", None)
        if role is not None:
            source["policy"] = policies.get(role)
        sources.append(source)
    filled = {**template, "sources": sources, **overrides}
    if not filled.get("completion_code"):
        filled.pop("completion_code", None)
    return filled
