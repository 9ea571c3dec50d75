"""`humanlike studies ...` and `humanlike export ...`: the experimenter's calls on the command line.

    humanlike studies create --file study.json       the draft study: {"slug", "status"}
    humanlike studies open SLUG [--submit] [--no-progress]   record, render (jobs run here), open
    humanlike studies close SLUG
    humanlike studies list [--json]
    humanlike studies show SLUG                      counts only while open
    humanlike export labels|summary|participants|behaviour|themes|ranking|plan --study SLUG
        --out PATH
    humanlike export leaderboard --game GAME --out PATH   agents by humanness ratio, closed studies

`studies open` runs the `record_demos` and `render_clips` jobs it needs in this process (a worker
need not run), each only if it claims it: one a worker claimed first (`humanlike run` beside it)
is followed to its end instead, never run twice (`app.jobs.submit.run_job_in_process`); progress
on stderr either way (`--no-progress` for none). `--submit` only queues them and exits 3 while
they are pending. The same calls as `POST /api/studies...` (`app.study.studies`); a refusal
prints the protocol's code and exits 1 (2 for a bad file), as does a job that failed, whoever
ran it (`open_failed`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from app.cli_support import CommandError, ProgressBar, say_following
from app.db import open_database
from app.jobs.kinds import JobParamsError
from app.jobs.submit import run_job_in_process
from app.models import Job, JobStatus, StudyStatus
from app.settings import get_settings
from app.study.exports import export_csv, export_leaderboard
from app.study.opening import advance_open, close_study
from app.study.studies import (
    StudyCreate,
    StudyError,
    audit,
    create_study,
    get_study,
    list_studies,
    study_dict,
)
from app.tasks import KINDS

EXIT_PENDING = 3
STUDY_EXPORTS = ("labels", "summary", "participants", "behaviour", "themes", "ranking", "plan")
"""`app.study.exports.EXPORTS`, written out so that building the command line does not import
the statistics (tests/app/study/test_study_api.py holds the two equal)."""


def add_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    studies = subparsers.add_parser("studies", help="human-or-machine studies")
    commands = studies.add_subparsers(dest="studies_command", required=True)
    create = commands.add_parser("create", help="a draft study from a JSON file")
    create.add_argument("--file", required=True, type=Path)
    create.set_defaults(handler=command_create)
    opening = commands.add_parser("open", help="render the clips if needed, then open")
    opening.add_argument("slug")
    opening.add_argument("--submit", action="store_true", help="queue the jobs, do not run them")
    opening.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    opening.set_defaults(handler=command_open)
    close = commands.add_parser("close", help="close a study (its results become visible)")
    close.add_argument("slug")
    close.set_defaults(handler=command_close)
    listing = commands.add_parser("list", help="every study")
    listing.add_argument("--json", action="store_true")
    listing.set_defaults(handler=command_list)
    show = commands.add_parser("show", help="one study (counts only while open)")
    show.add_argument("slug")
    show.set_defaults(handler=command_show)

    # `humanlike export` is shared with `export demos` (app.play.commands): join its commands.
    export = subparsers.choices.get("export") or subparsers.add_parser(
        "export", help="export recorded data"
    )
    exports = next(
        (action for action in export._actions if isinstance(action, argparse._SubParsersAction)),
        None,
    ) or export.add_subparsers(dest="export_command", required=True)
    for name in STUDY_EXPORTS:
        parser = exports.add_parser(name, help=f"a closed study's {name}.csv")
        parser.add_argument("--study", required=True)
        parser.add_argument("--out", required=True, type=Path)
        parser.set_defaults(handler=command_export, name=name)
    board = exports.add_parser("leaderboard", help="a game's leaderboard over its closed studies")
    board.add_argument("--game", required=True)
    board.add_argument("--out", required=True, type=Path)
    board.set_defaults(handler=command_export_leaderboard)


def _print(value: Any) -> None:
    print(json.dumps(value, sort_keys=True, default=str), flush=True)


def _refused(error: Any) -> CommandError:
    return CommandError(f"{error.code}: {error.message}")


def command_create(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    try:
        spec = StudyCreate.model_validate(json.loads(args.file.read_text()))
    except (OSError, ValueError) as error:
        if isinstance(error, ValidationError):
            problems = "; ".join(
                f"{'.'.join(str(part) for part in item['loc'])}: {item['msg']}"
                for item in error.errors()
            )
            print(f"humanlike: {problems}", file=sys.stderr)
        else:
            print(f"humanlike: cannot read {args.file}: {error}", file=sys.stderr)
        return 2
    settings = get_settings()
    with open_database(settings.database_url) as sessions, sessions() as session:
        try:
            study = create_study(session, spec, None)
        except StudyError as error:
            raise _refused(error) from None
        except JobParamsError as error:
            print(f"humanlike: {error}", file=sys.stderr)
            return 2
        audit(session, None, "study.create", study)
        session.commit()
        _print({"slug": study.name, "status": study.status.value})
    return 0


def command_open(args: argparse.Namespace) -> int:
    settings = get_settings()
    with open_database(settings.database_url) as sessions:
        while True:
            with sessions() as session:
                try:
                    study = get_study(session, args.slug)
                    step = advance_open(
                        session, study, None, KINDS, max_clips=settings.study_open_max_clips
                    )
                except StudyError as error:
                    raise _refused(error) from None
                except JobParamsError as error:
                    raise CommandError(f"open_failed: {error}") from None
                session.commit()
                if step["status"] == "open":
                    _print({"slug": study.name, "status": "open"})
                    return 0
            if args.submit:
                _print({"slug": args.slug, **step})
                return EXIT_PENDING
            # The queued jobs first, run here when this process claims them; then those a
            # worker runs, followed.
            waiting = [
                state["id"]
                for status in (JobStatus.QUEUED, JobStatus.RUNNING)
                for state in step["progress"]["jobs"]
                if state["status"] == status.value
            ]
            for job_id in waiting:
                _run_or_follow(settings, sessions, job_id, not args.no_progress)


def _run_or_follow(settings: Any, sessions: Any, job_id: int, progress: bool) -> None:
    """Run the job here, or follow the worker that claimed it first, to its end; `open_failed`
    when it did not succeed."""
    print(f"humanlike: job {job_id}", file=sys.stderr, flush=True)
    with ProgressBar(progress) as bar:
        job: Job = run_job_in_process(
            settings, KINDS, job_id, bar.update, session_factory=sessions, on_follow=say_following
        )
    if job.status != JobStatus.SUCCEEDED:
        reason = (job.error or "").strip().splitlines()[-1:] or ["no error recorded"]
        raise CommandError(
            f"open_failed: job {job_id} {job.status.value}: {reason[0]} "
            f"(humanlike jobs show {job_id} has its log)"
        )


def command_close(args: argparse.Namespace) -> int:
    settings = get_settings()
    with open_database(settings.database_url) as sessions, sessions() as session:
        try:
            study = get_study(session, args.slug)
            close_study(session, study, None)
        except StudyError as error:
            raise _refused(error) from None
        session.commit()
        _print({"slug": study.name, "status": study.status.value})
    return 0


def command_list(args: argparse.Namespace) -> int:
    settings = get_settings()
    with open_database(settings.database_url) as sessions, sessions() as session:
        rows = [
            {"slug": s.name, "title": s.title, "game": s.game, "status": s.status.value}
            for s in list_studies(session)
        ]
    if args.json:
        _print(rows)
    else:
        for row in rows:
            print(f"{row['slug']:<32} {row['status']:<8} {row['game']:<8} {row['title']}")
    return 0


def command_show(args: argparse.Namespace) -> int:
    settings = get_settings()
    with open_database(settings.database_url) as sessions, sessions() as session:
        try:
            study = get_study(session, args.slug)
        except StudyError as error:
            raise _refused(error) from None
        described = study_dict(session, study)
        if study.status == StudyStatus.CLOSED:
            audit(session, None, "unblind", study, view="cli")
            session.commit()
    _print(described)
    return 0


def command_export(args: argparse.Namespace) -> int:
    settings = get_settings()
    with open_database(settings.database_url) as sessions, sessions() as session:
        try:
            study = get_study(session, args.study)
            text = export_csv(session, study, args.name, None)
        except StudyError as error:
            raise _refused(error) from None
        args.out.write_text(text)
        session.commit()
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def command_export_leaderboard(args: argparse.Namespace) -> int:
    """leaderboard-GAME.csv over every closed study of the game (`app.study.exports`)."""
    settings = get_settings()
    with open_database(settings.database_url) as sessions, sessions() as session:
        text = export_leaderboard(session, args.game, None)
        args.out.write_text(text)
        session.commit()
    print(f"wrote {args.out}", file=sys.stderr)
    return 0
