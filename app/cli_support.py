"""What every `humanlike` subcommand shares, in a module of its own so that the command modules
of each capability (e.g. `app.play.commands`) and `app.cli`, which includes them, import it
without importing each other: the refusal every command raises, and the progress bar of the
commands that run or follow jobs."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from app.models import Job


class CommandError(RuntimeError):
    """A command cannot do what was asked; the message says why (exit status 1)."""


def say_following(job: Job) -> None:
    """Tell stderr that a worker claimed the job first, so that its run is followed, not
    repeated (`app.jobs.submit.run_job_in_process`'s `on_follow`)."""
    print(f"humanlike: job {job.id} runs on worker {job.claimed_by}: following it",
          file=sys.stderr, flush=True)  # fmt: skip


class ProgressBar:
    """A rich progress bar on stderr fed with the job's progress reports."""

    def __init__(self, enabled: bool) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>5.1f}%"),
            TextColumn("{task.fields[detail]}"),
            TimeElapsedColumn(),
            console=Console(stderr=True),
            disable=not enabled,
        )
        self.task = self.bar.add_task("starting", total=1.0, detail="")

    def __enter__(self) -> ProgressBar:
        self.bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.stop()

    def update(self, report: dict[str, Any]) -> None:
        fraction = report.get("fraction")
        detail = ""
        if report.get("total") is not None and report.get("done") is not None:
            detail = f"{report['done']:,.0f}/{report['total']:,.0f} {report.get('unit', '')}"
        speed = report.get("steps_per_second")
        if speed:
            detail += f" {speed:,.0f} steps/s"
        self.bar.update(
            self.task,
            completed=float(fraction) if isinstance(fraction, int | float) else None,
            description=str(report.get("phase", "running")),
            detail=detail,
        )
