"""`humanlike jobs ...` and `humanlike policies ...`: the job system on the command line.

    humanlike jobs run KIND [--param KEY=VALUE ...]     run it here (no worker), progress on
                                                        stderr, the result as JSON on stdout
    humanlike jobs submit KIND [--param KEY=VALUE ...]  queue it for a worker: {"id": N}
    humanlike jobs list [--status S] [--kind K] [--limit N] [--json]
    humanlike jobs show ID [--json]
    humanlike jobs wait ID [--timeout S]                block until it ends, print like run
    humanlike jobs cancel ID
    humanlike jobs kinds [--json]                       the kinds and their parameters
    humanlike policies list [--game G] [--json]
    humanlike policies show ID [--json]
    humanlike policies import FILE --name NAME
    humanlike policies export ID --out FILE

Parameters are `--param key=value`, dotted keys for nested fields (`--param demos.source=human`);
a value is parsed as JSON when it parses (`alpha=0.5`, `alphas=[0,0.5,1]`), else kept as a
string. `run` runs the job here unless a worker claims it first; then it follows the worker's
run (its progress on stderr). Exit status of `run` and `wait`: 0 when the job succeeded, 1 when
it failed or was cancelled, 2 for bad parameters (the message names the field), 130 when
interrupted (Ctrl-C: a job run here goes back to the queue, its checkpoint kept; one a worker
runs goes on there). These are the calls of
`app.jobs.submit`, the same the JSON API and the console make; docs/jobs.md has every kind.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from app.cli_support import CommandError, ProgressBar, say_following
from app.db import open_database
from app.jobs.kinds import JobParamsError
from app.jobs.submit import (
    FINISHED,
    cancel_job,
    job_dict,
    nest_params,
    parse_param,
    run_job_in_process,
    submit_job,
)
from app.models import Job, JobStatus, Policy
from app.policies import (
    PolicyStoreError,
    export_policy,
    get_policy_row,
    import_policy,
    policy_dict,
    policy_file,
)
from app.settings import get_settings
from app.tasks import KINDS

EXIT_FAILED = 1
EXIT_BAD_PARAMS = 2
EXIT_INTERRUPTED = 130


def add_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    jobs = subparsers.add_parser("jobs", help="run, queue and watch jobs (training, evaluation…)")
    commands = jobs.add_subparsers(dest="jobs_command", required=True)

    def with_params(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("kind", help="a job kind (`humanlike jobs kinds` lists them)")
        parser.add_argument(
            "--param",
            "-p",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="a parameter; dotted keys for nested ones (demos.source=human); JSON values",
        )

    run = commands.add_parser("run", help="run a job in this process and print its result")
    with_params(run)
    run.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    run.set_defaults(handler=command_jobs_run)

    submit = commands.add_parser("submit", help="queue a job for a worker; prints its id")
    with_params(submit)
    submit.set_defaults(handler=command_jobs_submit)

    listing = commands.add_parser("list", help="the newest jobs")
    listing.add_argument("--status", choices=["queued", "running", "succeeded", "failed",
                                              "cancelled"])  # fmt: skip
    listing.add_argument("--kind")
    listing.add_argument("--limit", type=int, default=50)
    listing.add_argument("--json", action="store_true", help="one JSON array")
    listing.set_defaults(handler=command_jobs_list)

    show = commands.add_parser("show", help="one job: parameters, progress, result, log")
    show.add_argument("id", type=int)
    show.add_argument("--json", action="store_true")
    show.set_defaults(handler=command_jobs_show)

    wait = commands.add_parser("wait", help="block until a job ends; print its result")
    wait.add_argument("id", type=int)
    wait.add_argument("--timeout", type=float, default=None, help="give up after S seconds")
    wait.add_argument("--no-progress", action="store_true")
    wait.set_defaults(handler=command_jobs_wait)

    cancel = commands.add_parser("cancel", help="cancel a queued job, stop a running one")
    cancel.add_argument("id", type=int)
    cancel.set_defaults(handler=command_jobs_cancel)

    kinds = commands.add_parser("kinds", help="the job kinds and their parameters")
    kinds.add_argument("--json", action="store_true", help="JSON schemas of the parameters")
    kinds.set_defaults(handler=command_jobs_kinds)

    policies = subparsers.add_parser("policies", help="trained policies in the artifact store")
    policy_commands = policies.add_subparsers(dest="policies_command", required=True)
    plist = policy_commands.add_parser("list", help="every policy")
    plist.add_argument("--game")
    plist.add_argument("--json", action="store_true")
    plist.set_defaults(handler=command_policies_list)
    pshow = policy_commands.add_parser("show", help="one policy: file, game, α, T, teacher, …")
    pshow.add_argument("id", type=int)
    pshow.add_argument("--json", action="store_true")
    pshow.set_defaults(handler=command_policies_show)
    pimport = policy_commands.add_parser("import", help="copy a policy file into the store")
    pimport.add_argument("file", type=Path)
    pimport.add_argument("--name", required=True)
    pimport.set_defaults(handler=command_policies_import)
    pexport = policy_commands.add_parser("export", help="copy a stored policy's file out")
    pexport.add_argument("id", type=int)
    pexport.add_argument("--out", required=True, type=Path)
    pexport.set_defaults(handler=command_policies_export)


def _print_json(value: Any) -> None:
    print(json.dumps(value, sort_keys=True), flush=True)


def _bad_params(error: Exception) -> int:
    print(f"humanlike: {error}", file=sys.stderr)
    return EXIT_BAD_PARAMS


def _submit(args: argparse.Namespace) -> int:
    """Submit the job the arguments describe; its id (raises JobParamsError)."""
    params = nest_params([parse_param(text) for text in args.param])
    with open_database(get_settings().database_url) as sessions, sessions() as session:
        job = submit_job(session, KINDS, args.kind, params)
        session.commit()
        return job.id


def _outcome(job: Any) -> int:
    """Print a finished job's result (or its failure) as the last stdout line; the exit status."""
    if job.status == JobStatus.SUCCEEDED:
        print(f"job {job.id} succeeded", file=sys.stderr)
        _print_json(job.result)
        return 0
    if job.status == JobStatus.QUEUED:
        print(f"job {job.id} was interrupted and is back in the queue", file=sys.stderr)
        _print_json({"id": job.id, "status": job.status.value})
        return EXIT_INTERRUPTED
    if job.status == JobStatus.RUNNING:
        print(
            f"job {job.id} goes on on worker {job.claimed_by} (humanlike jobs wait {job.id})",
            file=sys.stderr,
        )
        _print_json({"id": job.id, "status": job.status.value})
        return EXIT_INTERRUPTED
    print(f"job {job.id} {job.status.value}: {job.error or ''}".rstrip(), file=sys.stderr)
    _print_json({"id": job.id, "status": job.status.value, "error": job.error})
    return EXIT_FAILED


def command_jobs_run(args: argparse.Namespace) -> int:
    settings = get_settings()
    settings.ensure_dirs()
    try:
        job_id = _submit(args)
    except JobParamsError as error:
        return _bad_params(error)
    stop = threading.Event()

    def interrupt(_signum: int, _frame: Any) -> None:
        print("stopping (a job run here goes back to the queue)…", file=sys.stderr)
        stop.set()

    previous = signal.signal(signal.SIGINT, interrupt)
    try:
        with ProgressBar(not args.no_progress) as bar:
            job = run_job_in_process(
                settings, KINDS, job_id, bar.update, stop=stop, on_follow=say_following
            )
    finally:
        signal.signal(signal.SIGINT, previous)
    return _outcome(job)


def command_jobs_submit(args: argparse.Namespace) -> int:
    try:
        job_id = _submit(args)
    except JobParamsError as error:
        return _bad_params(error)
    _print_json({"id": job_id})
    return 0


def _get_job(session: Any, job_id: int) -> Any:
    job = session.get(Job, job_id)
    if job is None:
        raise CommandError(f"no job with id {job_id}")
    return job


def command_jobs_list(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    query = select(Job).order_by(Job.id.desc()).limit(args.limit)
    if args.status:
        query = query.where(Job.status == args.status)
    if args.kind:
        query = query.where(Job.kind == args.kind)
    with open_database(get_settings().database_url) as sessions, sessions() as session:
        jobs = list(session.scalars(query))
        if args.json:
            _print_json([job_dict(job, with_log=False) for job in jobs])
            return 0
        for job in jobs:
            fraction = (job.progress or {}).get("fraction")
            done = f"{fraction:.0%}" if isinstance(fraction, int | float) else "-"
            print(f"{job.id}\t{job.kind}\t{job.status.value}\t{done}\t{job.created_at:%F %T}")
    return 0


def command_jobs_show(args: argparse.Namespace) -> int:
    with open_database(get_settings().database_url) as sessions, sessions() as session:
        described = job_dict(_get_job(session, args.id))
    if args.json:
        _print_json(described)
        return 0
    for key in ("id", "kind", "status", "attempts", "parent_id", "created_at", "finished_at"):
        print(f"{key}: {described[key]}")
    print(f"params: {json.dumps(described['params'], sort_keys=True)}")
    print(f"demo episodes: {len(described['demo_episode_ids'])}")
    progress = {key: value for key, value in described["progress"].items() if key != "curve"}
    print(f"progress: {json.dumps(progress, sort_keys=True)}")
    print(f"result: {json.dumps(described['result'], sort_keys=True)}")
    if described["error"]:
        print(f"error: {described['error']}")
    print("log:")
    print(described["log"].rstrip())
    return 0


def command_jobs_wait(args: argparse.Namespace) -> int:
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    with open_database(get_settings().database_url) as sessions:
        with ProgressBar(not args.no_progress) as bar:
            while True:
                with sessions() as session:
                    job = _get_job(session, args.id)
                if job.progress:
                    bar.update(job.progress)
                if job.status in FINISHED:
                    break
                if deadline is not None and time.monotonic() > deadline:
                    raise CommandError(f"job {args.id} is still {job.status.value}")
                time.sleep(0.5)
        with sessions() as session:
            job = session.get_one(Job, args.id)
    return _outcome(job)


def command_jobs_cancel(args: argparse.Namespace) -> int:
    with open_database(get_settings().database_url) as sessions, sessions() as session:
        job = cancel_job(session, _get_job(session, args.id))
        session.commit()
        _print_json(
            {"id": job.id, "status": job.status.value, "cancel_requested": job.cancel_requested}
        )
    return 0


def command_jobs_kinds(args: argparse.Namespace) -> int:
    if args.json:
        _print_json(
            {name: kind.params_model.model_json_schema() for name, kind in sorted(KINDS.items())}
        )
        return 0
    for name, kind in sorted(KINDS.items()):
        fields = ", ".join(kind.params_model.model_fields)
        print(f"{name}\t{kind.description}\n\t{fields}")
    return 0


def described_here(row: Policy, settings: Any) -> dict[str, Any]:
    """`policy_dict` and, for whoever runs the command on this machine, `file`: the absolute
    path of a local file of the policy (the directory store's own, or this host's cached copy
    of the database's; the API gives the path in the store only)."""
    from sqlalchemy.orm import object_session

    session = object_session(row)
    assert session is not None
    return {**policy_dict(row), "file": str(policy_file(session, settings, row).resolve())}


def command_policies_list(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    settings = get_settings()
    query = select(Policy).order_by(Policy.id)
    if args.game:
        query = query.where(Policy.game == args.game)
    with open_database(settings.database_url) as sessions, sessions() as session:
        rows = list(session.scalars(query))
        if args.json:
            _print_json([described_here(row, settings) for row in rows])
            return 0
        for row in rows:
            alpha = "-" if row.alpha is None else f"{row.alpha:g}"
            average = ((row.metrics or {}).get("evaluation") or {}).get("average")
            score = "-" if average is None else f"{average:.2f}"
            print(f"{row.id}\t{row.name}\t{row.game}\t{row.algorithm}\tα={alpha}\tavg={score}")
    return 0


def command_policies_show(args: argparse.Namespace) -> int:
    settings = get_settings()
    with open_database(settings.database_url) as sessions, sessions() as session:
        try:
            described = described_here(get_policy_row(session, args.id), settings)
        except PolicyStoreError as error:
            raise CommandError(str(error)) from None
    if args.json:
        _print_json(described)
        return 0
    for key, value in described.items():
        shown = json.dumps(value) if isinstance(value, dict | list) else value
        print(f"{key}: {shown}")
    return 0


def command_policies_import(args: argparse.Namespace) -> int:
    settings = get_settings()
    settings.ensure_dirs()
    with open_database(settings.database_url) as sessions, sessions() as session:
        try:
            row = import_policy(session, settings, args.file, args.name)
        except PolicyStoreError as error:
            raise CommandError(str(error)) from None
        session.commit()
        _print_json({"id": row.id, "name": row.name, "game": row.game, "path": row.path})
    return 0


def command_policies_export(args: argparse.Namespace) -> int:
    settings = get_settings()
    with open_database(settings.database_url) as sessions, sessions() as session:
        try:
            path = export_policy(session, settings, args.id, args.out)
        except PolicyStoreError as error:
            raise CommandError(str(error)) from None
    _print_json({"id": args.id, "out": str(path)})
    return 0
