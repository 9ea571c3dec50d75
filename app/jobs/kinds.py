"""What a job is: a kind, its parameters, the context it runs in, the registry of kinds; and the
built-in kinds.

A job kind is a `JobKind`: a name, a pydantic model of its parameters (checked when the job is
enqueued, so a bad request fails at once with a message naming the field, and again when it
runs) and a `run(context, params)` function returning the job's result (a JSON-able dict). A
`Registry` holds kinds by name; the engine imports no kind: the one list of them is built above
it (`app.tasks.KINDS`) and handed to the worker and to `submit_job`.

`run` receives a `JobContext`: the job's id, frozen demo episode ids, settings, a session
factory and the registry its worker runs (a kind that fans out submits its children there),
plus `report_progress(...)` (stored on the job for the admin pages) and `should_stop()`: true
once the job was cancelled or the worker is shutting down. A long job checks it between units
of work and raises `JobStopped`; the worker then marks the job cancelled, or puts it back in the
queue when the worker itself is stopping.

It also has `log(message)` (a timestamped line in `jobs.log`), `artifacts` (the artifact store,
`app.artifacts`: what a job makes goes there, written through `artifacts.staging(prefix)`),
`checkpoint_name` (`checkpoints/job-{id}.ckpt`, the same for every attempt of the job, so a
requeued job resumes where the last attempt saved, on whichever host it runs) and
`trainer_progress(phase, start, end)`, the callback a trainer's `progress=` takes, turning its
`agents.training.Progress` into the report stored on `jobs.progress` (`app.jobs.progress`).

Parameters shared by every kind have the same names everywhere: `game`, `seed`, `name` (of the
policy made), `policy` (a policy id), `bot` (a scripted player's name), `teacher` (a policy id),
`episodes` (how many) and `demos` (an `app.demos.DemoSelection`, frozen into the job's demo
episode ids when it is submitted, `app.jobs.submit`).

Built-in kinds: `noop` (returns its `echo` parameter) and `sleep` (sleeps `seconds` in small
steps, reporting progress and honouring `should_stop()`), used to exercise the queue end to end.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined
from sqlalchemy.orm import Session, sessionmaker

from agents.configs import Seed as Seed  # every kind's seed parameters
from agents.configs import field_bounds
from app.artifacts import ArtifactStore, artifact_store
from app.jobs.progress import ProgressReporter, TrainerProgressCallback
from app.settings import Settings

LOG_LIMIT = 64 * 1024
"""Characters of `jobs.log` kept (its tail)."""


class JobParamsError(ValueError):
    """The parameters of a job do not fit its kind; the message names the offending fields.

    `problems` lists them as (dotted field name, message) pairs, e.g. `("demos", "no recorded
    episode matches the selection")`; the HTTP API answers them as the 422's details."""

    def __init__(self, message: str, problems: Sequence[tuple[str, str]] = ()) -> None:
        super().__init__(message)
        self.problems = list(problems)


class FieldError(ValueError):
    """Raised by a parameter model's own validators to name the field a problem is about
    (a model validator has no field of its own: `alpha = 0.5 needs a teacher` names `teacher`)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


def _problem(item: Any) -> tuple[str, str]:
    """A validation problem as (field, message): a validator's own message as it wrote it
    (pydantic puts "Value error, " before it), else pydantic's."""
    error = (item.get("ctx") or {}).get("error")
    if isinstance(error, FieldError):
        return error.field, error.message
    own = item["type"] == "value_error" and isinstance(error, ValueError)
    field = ".".join(str(part) for part in item["loc"]) or "params"
    return field, str(error) if own else item["msg"]


class JobStopped(Exception):
    """Raised by a job's `run` when `context.should_stop()` turned true."""


EMPTY_LIST = "an empty list is no setting: leave the field out for its default"


@dataclass(frozen=True)
class FromConfig:
    """Marks a parameter as the field `name` of the trainer config `config` (its bounds)."""

    config: type
    name: str


def config_field(
    config: type,
    name: str,
    default: Any = PydanticUndefined,
    *,
    default_factory: Callable[[], Any] | None = None,
) -> Any:
    """A kind's parameter that sets `config`'s field `name`: pydantic checks it against that
    field's bounds (`agents.configs`), which are written nowhere else. Items of a list keep
    their own type's bounds (`list[Width]`)."""
    if default_factory is not None:
        info: FieldInfo = Field(default_factory=default_factory)
    else:
        info = Field(default=default)
    info.metadata.extend([*field_bounds(config, name), FromConfig(config, name)])
    return info


class JobParams(BaseModel):
    """The parameters of a kind. A list given empty (`[]`) for a field whose default is not an
    empty list (None, the game's preset, or a list of its own) is refused, naming the field: it
    would stand for "none" (no hidden layers, an empty α grid) where the caller, a launch form
    left empty above all, meant the default (docs/console.md). No number may be NaN or infinite
    (JSON's `Infinity` or `1e400` from the command line): each is refused, naming its field."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    @model_validator(mode="after")
    def _no_empty_list_for_a_default(self) -> Self:
        for name, info in type(self).model_fields.items():
            value = getattr(self, name)
            if name in self.model_fields_set and isinstance(value, list) and not value:
                if info.get_default(call_default_factory=True) != []:
                    raise FieldError(name, EMPTY_LIST)
        return self


@dataclass
class JobContext:
    job_id: int
    demo_episode_ids: list[Any]
    settings: Settings
    session_factory: sessionmaker[Session]
    kinds: Registry
    """The kinds the job's worker runs (`app.jobs.children` submits and runs children of them)."""
    report_progress: Callable[[dict[str, Any]], None]
    should_stop: Callable[[], bool]
    write_log: Callable[[str], None] | None = None
    """Where `log` sends its lines (the worker's heartbeat, which appends them to `jobs.log`)."""
    progress: ProgressReporter = field(init=False)

    def __post_init__(self) -> None:
        self.progress = ProgressReporter(self.report_progress)

    def log(self, message: str) -> None:
        """A line in the job's log, stamped with the UTC time."""
        stamp = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        line = f"{stamp} {message}"
        if self.write_log is not None:
            self.write_log(line)

    @property
    def artifacts(self) -> ArtifactStore:
        """The artifact store this job's outputs go to (`HUMANLIKE_ARTIFACT_STORE`)."""
        return artifact_store(self.settings, self.session_factory.kw["bind"])

    @property
    def checkpoint_name(self) -> str:
        """The artifact a training job keeps its checkpoint in; the same on every attempt."""
        return f"checkpoints/job-{self.job_id}.ckpt"

    def trainer_progress(
        self, phase: str | None = None, start: float = 0.0, end: float = 1.0
    ) -> TrainerProgressCallback:
        """A trainer's `progress=` callback, its fraction mapped onto [start, end] of the job."""
        return self.progress.stage(phase, start, end)


@dataclass(frozen=True)
class JobKind:
    name: str
    params_model: type[JobParams]
    run: Callable[[JobContext, Any], dict[str, Any]]
    uses_torch: bool = False
    """The worker sets torch's thread count (`HUMANLIKE_TORCH_THREADS`) before running it."""
    check: Callable[[Session, Any], None] | None = None
    """Checks at submission that need the database (a policy id exists and plays the job's
    game); raises `JobParamsError` naming the field."""
    description: str = ""

    def parse_params(self, params: dict[str, Any]) -> JobParams:
        try:
            return self.params_model.model_validate(params)
        except ValidationError as error:
            problems = [_problem(item) for item in error.errors()]
            text = "; ".join(f"{name}: {message}" for name, message in problems)
            message = f"bad parameters for a {self.name} job: {text}"
            raise JobParamsError(message, problems) from None


class Registry(Mapping[str, JobKind]):
    """Job kinds by name, built once from an explicit list (procrastinate's `App.tasks`)."""

    def __init__(self, kinds: Iterable[JobKind]) -> None:
        self._kinds: dict[str, JobKind] = {}
        for kind in kinds:
            if kind.name in self._kinds:
                raise ValueError(f"job kind {kind.name!r} is listed twice")
            self._kinds[kind.name] = kind

    def __getitem__(self, name: str) -> JobKind:
        return self._kinds[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._kinds)

    def __len__(self) -> int:
        return len(self._kinds)

    def get_kind(self, name: str) -> JobKind:
        """The kind `name`, or a `JobParamsError` naming `kind` that lists the known ones."""
        if name not in self._kinds:
            message = f"unknown job kind {name!r}; known: {', '.join(sorted(self._kinds))}"
            raise JobParamsError(message, [("kind", message)])
        return self._kinds[name]


class NoopParams(JobParams):
    echo: Any = None


def run_noop(context: JobContext, params: NoopParams) -> dict[str, Any]:
    return {"echo": params.echo}


class SleepParams(JobParams):
    seconds: float = Field(ge=0, le=24 * 3600)
    step_s: float = Field(default=0.05, gt=0)


def run_sleep(context: JobContext, params: SleepParams) -> dict[str, Any]:
    started = time.monotonic()
    while (elapsed := time.monotonic() - started) < params.seconds:
        if context.should_stop():
            raise JobStopped
        context.report_progress({"elapsed_s": round(elapsed, 3), "total_s": params.seconds})
        time.sleep(min(params.step_s, params.seconds - elapsed))
    return {"slept_s": round(time.monotonic() - started, 3)}


NOOP = JobKind("noop", NoopParams, run_noop)
SLEEP = JobKind("sleep", SleepParams, run_sleep)
