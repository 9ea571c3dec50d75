"""What a job is: a kind, its parameters, the context it runs in; and the built-in kinds.

A job kind is a `JobKind`: a name, a pydantic model of its parameters (checked when the job is
enqueued, so a bad request fails at once with a message naming the field, and again when it
runs) and a `run(context, params)` function returning the job's result (a JSON-able dict). The
kinds a worker can run are listed in `app.jobs.queue.KINDS`; a kind defined in a module of its
own (training, clip rendering) is imported there explicitly.

`run` receives a `JobContext`: the job's id, frozen demo episode ids, settings and a session
factory, plus `report_progress(...)` (stored on the job for the admin pages) and
`should_stop()`: true once the job was cancelled or the worker is shutting down. A long job
checks it between units of work and raises `JobStopped`; the worker then marks the job
cancelled, or puts it back in the queue when the worker itself is stopping.

Built-in kinds: `noop` (returns its `echo` parameter) and `sleep` (sleeps `seconds` in small
steps, reporting progress and honouring `should_stop()`), used to exercise the queue end to end.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy.orm import Session, sessionmaker

from app.settings import Settings


class JobParamsError(ValueError):
    """The parameters of a job do not fit its kind; the message names the offending fields."""


class JobStopped(Exception):
    """Raised by a job's `run` when `context.should_stop()` turned true."""


class JobParams(BaseModel):
    model_config = ConfigDict(extra="forbid")


@dataclass
class JobContext:
    job_id: int
    demo_episode_ids: list[Any]
    settings: Settings
    session_factory: sessionmaker[Session]
    report_progress: Callable[[dict[str, Any]], None]
    should_stop: Callable[[], bool]


@dataclass(frozen=True)
class JobKind:
    name: str
    params_model: type[JobParams]
    run: Callable[[JobContext, Any], dict[str, Any]]

    def parse_params(self, params: dict[str, Any]) -> JobParams:
        try:
            return self.params_model.model_validate(params)
        except ValidationError as error:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in item['loc']) or 'params'}: {item['msg']}"
                for item in error.errors()
            )
            raise JobParamsError(f"bad parameters for a {self.name} job: {problems}") from None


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
