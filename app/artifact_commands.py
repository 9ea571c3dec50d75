"""`humanlike artifacts ...`: the artifact store from the command line.

- `artifacts migrate [--from DIR]`: copy the artifacts of a directory store (default
  `HUMANLIKE_ARTIFACTS_DIR`) into the configured store (the database on PostgreSQL), each
  checked by its SHA-256; what the store already holds unchanged is skipped, so it may run again
  (after a copy that was cut short, or to pick up what a host wrote meanwhile). The files are
  left where they are.
- `artifacts list [PREFIX]`: the configured store's artifacts (name, size, SHA-256).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.artifacts import ArtifactError, DirectoryStore, artifact_store, migrate_directory
from app.cli_support import CommandError
from app.db import open_database
from app.settings import get_settings


def add_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    artifacts = subparsers.add_parser("artifacts", help="the artifact store (migrate, list)")
    commands = artifacts.add_subparsers(dest="artifacts_command", required=True)
    migrate = commands.add_parser(
        "migrate", help="copy a directory of artifacts into the configured store, checksummed"
    )
    migrate.add_argument(
        "--from",
        dest="source",
        type=Path,
        help="the directory store to copy (default: HUMANLIKE_ARTIFACTS_DIR)",
    )
    migrate.set_defaults(handler=command_artifacts_migrate)
    listing = commands.add_parser("list", help="the configured store's artifacts")
    listing.add_argument("prefix", nargs="?", default="", help="only names starting with it")
    listing.set_defaults(handler=command_artifacts_list)


def command_artifacts_migrate(args: argparse.Namespace) -> int:
    settings = get_settings()
    source_dir = Path(args.source) if args.source is not None else settings.artifacts_dir
    if not source_dir.is_dir():
        raise CommandError(f"{source_dir} is not a directory of artifacts")
    with open_database(settings.database_url) as sessions:
        target = artifact_store(settings, sessions.kw["bind"])
        if isinstance(target, DirectoryStore) and target.root.resolve() == source_dir.resolve():
            raise CommandError(
                f"the configured store is the directory {source_dir} itself: set "
                "HUMANLIKE_ARTIFACT_STORE=database (the default on PostgreSQL) to migrate into "
                "the database"
            )
        try:
            report = migrate_directory(DirectoryStore(source_dir), target)
        except ArtifactError as error:
            raise CommandError(str(error)) from None
    print(
        json.dumps(
            {
                "from": str(source_dir),
                "to": settings.artifact_backend,
                "copied": len(report.copied),
                "unchanged": len(report.unchanged),
                "names": report.copied,
            },
            indent=2,
        )
    )
    return 0


def command_artifacts_list(args: argparse.Namespace) -> int:
    settings = get_settings()
    with open_database(settings.database_url) as sessions:
        store = artifact_store(settings, sessions.kw["bind"])
        for name in store.list(args.prefix):
            info = store.info(name)
            if info is not None:
                print(f"{info.size}\t{info.sha256}\t{name}")
    return 0
