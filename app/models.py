"""The data model of the whole product (SQLAlchemy 2.0 typed declarative models).

Tables, in the order the data flows (play, train, judge; see docs/architecture.md):

- Accounts: `users` (admins and experimenters; participants are not users).
- Play and recording: `participants` (anonymous people who consent and play), `episodes` (one
  play-through of one game by a human, a scripted bot or a trained policy), `steps` (one row per
  env step: the observation *before* the action as raw numpy bytes, the action, reward, the
  separate terminated/truncated flags and the latency stamps), `episode_events` (pauses,
  disconnects, reconnects), `server_instances` (the live web processes and their heartbeats,
  so that no process takes another live one's episodes for orphans). Following the Minari
  standard an episode of N steps has N+1 observations: the N in `steps` plus
  `episodes.final_observation`. Observations are `numpy.ndarray.tobytes()` of dtype
  `episodes.observation_dtype` and shape `episodes.observation_shape`.
- Training: `jobs` (the queue the worker claims from), `policies` (a trained policy file in the
  artifact store, with its metrics).
- Studies: `studies`, `study_sources` (the agents and humans a study compares), `clips` (rendered
  MP4s known to participants only by an opaque random token), `assignments` (one participant's
  seeded, stored clip order), `labels` ("human" or "machine" plus a comment) and `audit_log`
  (every unblinding and export).

Enumerations are stored as strings with a CHECK constraint (`Enum(native_enum=False)`), so SQLite
and PostgreSQL hold the same schema. Timestamps are timezone-aware UTC in Python on both
backends (`UTCDateTime`). Constraint names follow `NAMING_CONVENTION`, which Alembic's batch mode
on SQLite needs to alter or drop them.
"""

from __future__ import annotations

import enum
import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy import Enum as SAEnum
from sqlalchemy import false as sa_false
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, synonym

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_uuid() -> str:
    return str(uuid.uuid4())


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend.

    SQLite has no time zones: values are stored as naive UTC and handed back aware, so that
    comparisons such as "heartbeat older than 60 s" work the same as on PostgreSQL.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: pass an aware UTC datetime")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


def string_enum(enum_class: type[enum.Enum], name: str) -> SAEnum:
    """A VARCHAR + CHECK column storing the enum's *values* (not its member names)."""
    return SAEnum(
        enum_class,
        name=name,
        native_enum=False,
        create_constraint=True,
        length=32,
        values_callable=lambda members: [member.value for member in members],
        validate_strings=True,
    )


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSON, list[Any]: JSON}


class Role(enum.StrEnum):
    ADMIN = "admin"
    EXPERIMENTER = "experimenter"


class EpisodeSource(enum.StrEnum):
    HUMAN = "human"
    BOT = "bot"
    POLICY = "policy"


class EpisodeStatus(enum.StrEnum):
    RUNNING = "running"
    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    """The server instance that ran it died (found `running` with a foreign `server_instance`)."""
    ABANDONED = "abandoned"
    """The player left: the socket dropped and no resume came in time, or the player sent `stop`
    (`flags["ended_by"]` tells which). Kept, and flagged."""


class JobStatus(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


class StudyStatus(enum.StrEnum):
    DRAFT = "draft"
    OPEN = "open"
    CLOSED = "closed"


class Answer(enum.StrEnum):
    HUMAN = "human"
    MACHINE = "machine"


class User(Base):
    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    email: Mapped[str] = mapped_column(String(320), unique=True)
    """Stored lower-case."""
    password_hash: Mapped[str] = mapped_column(String(255))
    """argon2id, PHC string format."""
    role: Mapped[Role] = mapped_column(string_enum(Role, "user_role"))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_login_at: Mapped[datetime | None]


class LoginSession(Base):
    """A staff login: the session cookie carries a random token whose SHA-256 is `id`. A
    request is logged in only while its row exists, has not ended and has not expired, so
    logging out, deactivating the account or changing its password ends the login for every
    copy of the cookie."""

    __tablename__ = "login_sessions"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(index=True)
    ended_at: Mapped[datetime | None]
    ended_by: Mapped[str | None] = mapped_column(String(32))
    """logout, deactivated, password_changed."""


class Participant(Base):
    __tablename__ = "participants"

    id: Mapped[int] = mapped_column(primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    """SHA-256 hex of the bearer token handed to the participant (the token itself is not kept)."""
    replaced_token_hash: Mapped[str | None] = mapped_column(String(64), index=True)
    """The token a resume of the participant's assignment on another device ended: a request
    with it is told `resumed_elsewhere` (docs/study.md)."""
    consent_at: Mapped[datetime | None]
    consent_version: Mapped[str | None] = mapped_column(String(32))
    prolific_pid: Mapped[str | None] = mapped_column(String(64), index=True)
    prolific_study_id: Mapped[str | None] = mapped_column(String(64))
    prolific_session_id: Mapped[str | None] = mapped_column(String(64))
    mturk_worker_id: Mapped[str | None] = mapped_column(String(64), index=True)
    mturk_assignment_id: Mapped[str | None] = mapped_column(String(64))
    mturk_hit_id: Mapped[str | None] = mapped_column(String(64))
    user_agent: Mapped[str | None] = mapped_column(String(512))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    episodes: Mapped[list[Episode]] = relationship(back_populates="participant")


class Policy(Base):
    __tablename__ = "policies"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    game: Mapped[str] = mapped_column(String(32), index=True)
    algorithm: Mapped[str] = mapped_column(String(32))
    """dqn, ddpg, bc, gail, distill, hybrid, ...: the agents module that trained it."""
    alpha: Mapped[float | None] = mapped_column(Float)
    """The RL/human trade-off of a hybrid student; None for teachers and pure imitation."""
    teacher_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id", ondelete="SET NULL"))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    path: Mapped[str] = mapped_column(String(512))
    """The policy file's name in the artifact store (`app.artifacts`)."""
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Episode(Base):
    __tablename__ = "episodes"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_uuid)
    game: Mapped[str] = mapped_column(String(32))
    game_version: Mapped[str] = mapped_column(String(32))
    seed: Mapped[int | None] = mapped_column(BigInteger)
    source: Mapped[EpisodeSource] = mapped_column(string_enum(EpisodeSource, "episode_source"))
    bot_name: Mapped[str | None] = mapped_column(String(64))
    policy_id: Mapped[int | None] = mapped_column(
        ForeignKey("policies.id", ondelete="SET NULL"), index=True
    )
    participant_id: Mapped[int | None] = mapped_column(
        ForeignKey("participants.id", ondelete="SET NULL"), index=True
    )
    status: Mapped[EpisodeStatus] = mapped_column(
        string_enum(EpisodeStatus, "episode_status"), default=EpisodeStatus.RUNNING
    )
    score: Mapped[float | None] = mapped_column(Float)
    steps: Mapped[int] = mapped_column(Integer, default=0)
    fps: Mapped[int | None] = mapped_column(Integer)
    observation_dtype: Mapped[str | None] = mapped_column(String(16))
    """numpy dtype string (e.g. "uint8") of every observation of the episode."""
    observation_shape: Mapped[list[Any] | None]
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[datetime | None]
    final_observation: Mapped[bytes | None] = mapped_column(LargeBinary)
    """The (N+1)-th observation, after the last step (Minari convention)."""
    flags: Mapped[dict[str, Any]] = mapped_column(default=dict)
    server_instance: Mapped[str | None] = mapped_column(String(64))
    """Which server process ran the episode; a `running` episode of a dead one is interrupted."""

    participant: Mapped[Participant | None] = relationship(back_populates="episodes")
    policy: Mapped[Policy | None] = relationship()
    step_rows: Mapped[list[Step]] = relationship(
        back_populates="episode",
        order_by="Step.index",
        cascade="all, delete-orphan",
        passive_deletes=True,
    )
    events: Mapped[list[EpisodeEvent]] = relationship(
        back_populates="episode",
        order_by="EpisodeEvent.id",
        cascade="all, delete-orphan",
        passive_deletes=True,
    )

    __table_args__ = (Index("ix_episodes_game_source_status", "game", "source", "status"),)


class ServerInstance(Base):
    """A live web server process: its id (written on the episodes it runs), where it runs, and a
    heartbeat. Another process tells from this row whether the owner of a `running` episode is
    alive (`app.play.instances`); a process removes its row when it stops."""

    __tablename__ = "server_instances"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    heartbeat_at: Mapped[datetime] = mapped_column(default=utcnow)


class LimitEvent(Base):
    """One counted event of a sliding-window limiter (`app.web.limits.DatabaseWindowLimiter`):
    which limiter (`scope`), whose (the SHA-256 of the key: an address, an address and
    e-mail), and when (seconds since the epoch). Every web process and host counts these rows,
    so N processes allow the limit once; rows older than their window are deleted."""

    __tablename__ = "limit_events"
    __table_args__ = (Index("ix_limit_events_scope_key_hash_at", "scope", "key_hash", "at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    scope: Mapped[str] = mapped_column(String(32))
    key_hash: Mapped[str] = mapped_column(String(64))
    at: Mapped[float] = mapped_column(Float)


class GamePlace(Base):
    """A participant's game that runs (or waits paused for a resume) on a web process, by the
    SHA-256 of its client address (`app.play.places.SharedPlaces`): every process counts one
    address's games on all of them against `HUMANLIKE_PLAY_GAMES_PER_ADDRESS` and
    `HUMANLIKE_PLAY_PAUSED_PER_ADDRESS`. A place goes with its process's `server_instances` row,
    and counts only while that process's heartbeat is fresh."""

    __tablename__ = "game_places"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    server_instance: Mapped[str] = mapped_column(
        ForeignKey("server_instances.id", ondelete="CASCADE"), index=True
    )
    address_hash: Mapped[str] = mapped_column(String(64), index=True)
    paused_at: Mapped[float | None] = mapped_column(Float)
    """When its socket dropped (seconds since the epoch); None while it runs."""


class Step(Base):
    __tablename__ = "steps"

    episode_id: Mapped[str] = mapped_column(
        ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True
    )
    index: Mapped[int] = mapped_column(Integer, primary_key=True)
    observation: Mapped[bytes] = mapped_column(LargeBinary)
    """The observation the action was taken in (numpy bytes, see `Episode.observation_dtype`)."""
    action: Mapped[Any] = mapped_column(JSON)
    """An int for discrete games, a list of floats for continuous ones."""
    reward: Mapped[float] = mapped_column(Float)
    terminated: Mapped[bool] = mapped_column(Boolean)
    truncated: Mapped[bool] = mapped_column(Boolean)
    input_id: Mapped[int | None] = mapped_column(BigInteger)
    """The newest client input id applied at this step (None for bots and policies)."""
    seen_seq: Mapped[int | None] = mapped_column(BigInteger)
    """The frame seq the player had on screen when that input was made (latency stamp)."""
    wall_time: Mapped[float] = mapped_column(Float)
    """Seconds since the epoch when the step was taken."""
    info: Mapped[dict[str, Any]] = mapped_column(default=dict)

    episode: Mapped[Episode] = relationship(back_populates="step_rows")


class EpisodeEvent(Base):
    __tablename__ = "episode_events"

    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[str] = mapped_column(
        ForeignKey("episodes.id", ondelete="CASCADE"), index=True
    )
    step: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(32))
    """pause, resume, disconnect, reconnect, stop, ... (free-form so the protocol can grow)."""
    wall_time: Mapped[float] = mapped_column(Float)
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)

    episode: Mapped[Episode] = relationship(back_populates="events")


class Job(Base):
    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(64))
    """A key of `app.tasks.KINDS`."""
    status: Mapped[JobStatus] = mapped_column(
        string_enum(JobStatus, "job_status"), default=JobStatus.QUEUED
    )
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    demo_episode_ids: Mapped[list[Any]] = mapped_column(default=list)
    """Frozen when the job is created, so a rerun trains on exactly the same demonstrations."""
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    priority: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    """Workers claim the queued job of the highest priority first, the oldest among equals:
    0 for a job submitted by hand, `app.study.opening.OPENING_PRIORITY` (lower) for the jobs
    that opening a study queues."""
    claimed_by: Mapped[str | None] = mapped_column(String(128))
    heartbeat_at: Mapped[datetime | None]
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    progress: Mapped[dict[str, Any]] = mapped_column(default=dict)
    result: Mapped[dict[str, Any] | None]
    error: Mapped[str | None] = mapped_column(Text)
    log: Mapped[str] = mapped_column(Text, default="", server_default="")
    """The job's log: timestamped lines (`JobContext.log`), the traceback of a failure appended;
    only its last `app.jobs.kinds.LOG_LIMIT` characters are kept."""
    parent_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), index=True
    )
    """The job that made this one (a sweep's or a reproduction's children)."""
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]

    __table_args__ = (Index("ix_jobs_status_created_at", "status", "created_at"),)


class Study(Base):
    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    """The study's slug: its address `/s/{slug}` (`slug` is a synonym)."""
    game: Mapped[str] = mapped_column(String(32))
    description: Mapped[str] = mapped_column(Text, default="")
    status: Mapped[StudyStatus] = mapped_column(
        string_enum(StudyStatus, "study_status"), default=StudyStatus.DRAFT
    )
    clip_seconds: Mapped[float] = mapped_column(Float)
    clips_per_source: Mapped[int] = mapped_column(Integer, default=2)
    seed: Mapped[int] = mapped_column(BigInteger)
    """Root seed of clip selection and of every participant's clip order."""
    title: Mapped[str] = mapped_column(String(200), default="", server_default="")
    design: Mapped[str] = mapped_column(String(16), default="single", server_default="single")
    """`single` (one clip an item: human or machine?) or `paired` (two: which one is human?)."""
    practice: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa_false())
    """Participants play the game once (recorded as a practice human demo) before judging."""
    target_participants: Mapped[int | None] = mapped_column(Integer)
    completion_code: Mapped[str | None] = mapped_column(String(64))
    completion_url: Mapped[str | None] = mapped_column(String(1024))
    consent_text: Mapped[str] = mapped_column(Text, default="", server_default="")
    instructions: Mapped[str] = mapped_column(Text, default="", server_default="")
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    """The rest of the study's definition (`app.study.studies.StudyConfig`: the question, the
    items a participant sees per source, ...) and the progress of opening it (its jobs)."""
    plan: Mapped[dict[str, Any] | None] = mapped_column()
    """The sample-size plan made when the study was created (`app.study.planning.plan_study`:
    the difference it is powered to detect, the answers and participants that takes, the
    minimum detectable difference of its target), kept unchanged once it opens; None for a
    study made before plans were kept."""
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    opened_at: Mapped[datetime | None]
    closed_at: Mapped[datetime | None]

    sources: Mapped[list[StudySource]] = relationship(
        back_populates="study", cascade="all, delete-orphan", order_by="StudySource.id"
    )

    slug = synonym("name")


class StudySource(Base):
    """One arm of a study: humans, a bot, or one trained policy, under an experimenter's name."""

    __tablename__ = "study_sources"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(128))
    """Shown to experimenters only (e.g. "Hybrid α=0.93"); never sent to participants."""
    source: Mapped[EpisodeSource] = mapped_column(string_enum(EpisodeSource, "study_source_kind"))
    policy_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id", ondelete="RESTRICT"))
    bot_name: Mapped[str | None] = mapped_column(String(64))
    episode_ids: Mapped[list[Any]] = mapped_column(default=list)
    """The recorded episodes clips are cut from (human and bot sources; policies may roll out)."""
    selection: Mapped[dict[str, Any]] = mapped_column(default=dict)
    """A human source's demo selection (`demos.*` of the jobs, e.g. `{"source": "human"}`)."""
    attention_answer: Mapped[str | None] = mapped_column(String(16))
    """Set on an attention-check source: the answer its items must get (`human`/`machine`)."""

    study: Mapped[Study] = relationship(back_populates="sources")

    __table_args__ = (UniqueConstraint("study_id", "name"),)


class Clip(Base):
    __tablename__ = "clips"

    id: Mapped[int] = mapped_column(primary_key=True)
    token: Mapped[str] = mapped_column(String(64), unique=True)
    """Opaque and random (`secrets.token_urlsafe`): the only name a participant ever sees."""
    study_id: Mapped[int] = mapped_column(
        ForeignKey("studies.id", ondelete="CASCADE"), index=True, nullable=True
    )
    """NULL (with `source_id`) only on the clips of an explicit episode list (`render_clips`
    with `episode_ids`), which belong to no study; every clip a study reads has both."""
    source_id: Mapped[int] = mapped_column(
        ForeignKey("study_sources.id", ondelete="CASCADE"), index=True, nullable=True
    )
    episode_id: Mapped[str | None] = mapped_column(ForeignKey("episodes.id", ondelete="SET NULL"))
    start_step: Mapped[int] = mapped_column(Integer, default=0)
    """The episode state (steps taken) the clip's first frame shows."""
    frames: Mapped[int] = mapped_column(Integer)
    path: Mapped[str] = mapped_column(String(512))
    """The clip's name in the artifact store (`clips/{token}.mp4`, `app.artifacts`)."""
    width: Mapped[int | None] = mapped_column(Integer)
    height: Mapped[int | None] = mapped_column(Integer)
    fps: Mapped[int | None] = mapped_column(Integer)
    hud: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa_false())
    sha256: Mapped[str | None] = mapped_column(String(64))
    """Hex SHA-256 of the file's bytes (its ETag when served)."""
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    """The `render_clips` job that made it."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Assignment(Base):
    """One participant's pass through a study: the seeded clip order, stored."""

    __tablename__ = "assignments"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    seed: Mapped[int] = mapped_column(BigInteger)
    order: Mapped[list[Any]] = mapped_column(default=list)
    """The items in the order shown: `{"item": token, "clips": [clip id, ...]}` (two clips,
    left then right, in a paired study)."""
    token: Mapped[str] = mapped_column(String(64), unique=True)
    """Opaque and random: the assignment's name on the participant side."""
    played_episode_id: Mapped[str | None] = mapped_column(
        ForeignKey("episodes.id", ondelete="SET NULL")
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    completed_at: Mapped[datetime | None]

    labels: Mapped[list[Label]] = relationship(
        back_populates="assignment", cascade="all, delete-orphan", order_by="Label.id"
    )

    __table_args__ = (UniqueConstraint("study_id", "participant_id"),)


class Label(Base):
    __tablename__ = "labels"

    id: Mapped[int] = mapped_column(primary_key=True)
    assignment_id: Mapped[int] = mapped_column(ForeignKey("assignments.id", ondelete="CASCADE"))
    clip_id: Mapped[int] = mapped_column(ForeignKey("clips.id", ondelete="CASCADE"), index=True)
    """The item's clip (the left one in a paired study)."""
    answer: Mapped[Answer] = mapped_column(string_enum(Answer, "label_answer"))
    """In a paired study: `human` when the left clip was picked as the human one."""
    comment: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    position: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    """The item's place in the assignment's order (0-based)."""
    item: Mapped[str] = mapped_column(String(64), default="", server_default="")
    clip_right_id: Mapped[int | None] = mapped_column(ForeignKey("clips.id", ondelete="CASCADE"))
    response_ms: Mapped[int | None] = mapped_column(Integer)
    """From the end of the clip to the answer."""
    watched_ms: Mapped[int | None] = mapped_column(Integer)

    assignment: Mapped[Assignment] = relationship(back_populates="labels")

    __table_args__ = (
        UniqueConstraint("assignment_id", "position", name="uq_labels_assignment_position"),
    )


class AuditLog(Base):
    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    action: Mapped[str] = mapped_column(String(64))
    """e.g. login, unblind, export, job.create, job.cancel."""
    target: Mapped[str | None] = mapped_column(String(255))
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)


class Artifact(Base):
    """One artifact of the database store (`app.artifacts.DatabaseStore`): its bytes are the
    `artifact_chunks` rows of its id, in `seq` order."""

    __tablename__ = "artifacts"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(512), unique=True)
    """The relative name rows point to (`policies/policy-7.pt`, `clips/{token}.mp4`)."""
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ArtifactChunk(Base):
    """`CHUNK_BYTES` (the last one fewer) of an artifact's bytes."""

    __tablename__ = "artifact_chunks"

    artifact_id: Mapped[int] = mapped_column(
        ForeignKey("artifacts.id", ondelete="CASCADE"), primary_key=True
    )
    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    data: Mapped[bytes] = mapped_column(LargeBinary)
