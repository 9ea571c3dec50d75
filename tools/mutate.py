"""Mutation testing (mutmut) of the modules where a silent bug costs data or trust.

`make mutate` (or `python tools/mutate.py [GROUP ...]`) runs each group of
`[tool.humanlike.mutation]` in pyproject.toml on its own: mutmut mutates only that group's files
(and, where the group names them, only those functions) and runs only that group's test files
against each mutant (and of those, only the tests that reach the mutated function). Each group
works in `build/mutation/<group>/`: a scratch project whose app/, agents/, games/, tests/,
migrations/, static/ and docs/ (whose measured results some modules read at import) are links
to this tree and whose pyproject.toml is the group's mutmut
configuration; mutmut copies it into `build/mutation/<group>/mutants/`, which is kept between
runs: mutmut's cache there makes a second run test only what changed since the first (mutants
of edited functions, and the survivors of functions that new or edited tests now reach);
`--fresh` starts a group over. The summary (caught / total per group, the survivors, the time
taken) goes to `build/mutation/summary.md`; the survivors of a group are shown with
`cd build/mutation/<group> && mutmut show <name>`.

Not part of `make test` or .ci/run: a full run takes tens of minutes (docs/mutation.md).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "build" / "mutation"
LINKED = ["app", "agents", "games", "tests", "migrations", "static", "docs", "alembic.ini"]
MUTMUT = Path(sys.executable).parent / "mutmut"
# A mutant that makes its tests fail or run past mutmut's CPU-time limit (an endless loop, a
# wait that never ends) is caught; one that leaves them passing, or that no test reaches, is not.
CAUGHT = ("killed", "timeout")
# Logging calls say what happened to an operator; a mutant of one changes no behaviour.
DO_NOT_MUTATE_PATTERNS = [r"^\s*log\.(debug|info|warning|exception|error)\("]


def groups() -> dict[str, dict[str, Any]]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return dict(config["tool"]["humanlike"]["mutation"])


def selected(name: str, configured: dict[str, dict[str, Any]]) -> list[str]:
    """The groups `name` stands for: itself, else the groups named `name_*` (`study` is every
    study group); an unknown name is kept, to be refused."""
    if name in configured:
        return [name]
    return [group for group in configured if group.startswith(f"{name}_")] or [name]


def toml_list(values: list[str]) -> str:
    return "[" + ", ".join(json.dumps(value) for value in values) + "]"


def prepare(name: str, group: dict[str, Any], fresh: bool) -> Path:
    """The group's scratch project; mutmut's `mutants/` of an earlier run is kept unless
    `fresh`."""
    scratch = BUILD / name
    if fresh:
        shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True, exist_ok=True)
    for entry in LINKED:
        link = scratch / entry
        if not link.is_symlink():
            link.symlink_to(ROOT / entry)
    (scratch / "pyproject.toml").write_text(
        f"""[tool.mutmut]
source_paths = ["app", "agents", "games"]
only_mutate = {toml_list(group["files"])}
also_copy = ["migrations", "static", "docs", "alembic.ini"]
do_not_mutate_patterns = {toml_list(DO_NOT_MUTATE_PATTERNS)}
pytest_add_cli_args = ["-p", "no:cacheprovider", "-q"]
pytest_add_cli_args_test_selection = {toml_list(group["tests"])}
process_isolation = "forkserver"
# mutmut calls a mutant a timeout once its tests run 15 times (and 15 × this constant in seconds)
# longer than without it, by the wall clock. On a shared two-core machine the tests alone can
# run that much slower; a minute's constant keeps that from being counted as caught.
timeout_constant = 60

[tool.pytest.ini_options]
# A test a mutant leaves hanging is failed (caught) after `test_timeout` seconds (the group's,
# default five minutes).
timeout = {int(group.get("test_timeout", 300))}
# By a watchdog thread that ends the test process: the default (a signal) does not end a test
# hung in an event loop that will not stop, which held mutants for many minutes past the limit.
timeout_method = "thread"
"""
    )
    return scratch


def run_group(
    name: str,
    group: dict[str, Any],
    fresh: bool,
    only: list[str],
    sqlite_only: bool,
    children: int,
) -> dict[str, object]:
    """Run the group's mutants (`only` those, when given) and count the whole group's results.
    With `sqlite_only` the database tests run on SQLite alone (`HUMANLIKE_TEST_POSTGRES=skip`),
    which halves a database group's time; a mutant that only PostgreSQL would notice then
    survives, so the results say which way they were made."""
    scratch = prepare(name, group, fresh)
    env = {**os.environ, **({"HUMANLIKE_TEST_POSTGRES": "skip"} if sqlite_only else {})}
    started = time.monotonic()
    log_path = scratch / "mutmut.log"
    with log_path.open("w") as log_file:
        subprocess.run(
            [
                str(MUTMUT),
                "run",
                "--max-children",
                str(children),
                *(only or group.get("mutants", [])),
            ],
            cwd=scratch,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=env,
            check=False,
        )
    seconds = time.monotonic() - started
    results = subprocess.run(
        [str(MUTMUT), "results", "--all", "true"],
        cwd=scratch,
        capture_output=True,
        text=True,
        check=False,
    ).stdout
    statuses: dict[str, str] = {}
    for line in results.splitlines():
        mutant, _, status = line.strip().rpartition(": ")
        if mutant:
            statuses[mutant] = status
    patterns = group.get("mutants", [])
    if patterns:
        from fnmatch import fnmatch

        statuses = {m: s for m, s in statuses.items() if any(fnmatch(m, p) for p in patterns)}
    counts: dict[str, int] = {}
    for status in statuses.values():
        counts[status] = counts.get(status, 0) + 1
    return {
        "group": name,
        "seconds": round(seconds),
        "counts": counts,
        "survivors": sorted(f"{m}: {s}" for m, s in statuses.items() if s not in CAUGHT),
        "databases": "sqlite" if sqlite_only else "sqlite and postgresql",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "groups",
        nargs="*",
        help="groups to run (default: all); a prefix such as `study` runs every `study_*` group",
    )
    parser.add_argument(
        "--fresh", action="store_true", help="forget the earlier runs' results and start over"
    )
    parser.add_argument(
        "--mutants",
        nargs="+",
        default=[],
        metavar="NAME",
        help="run only these mutants (names or globs: the survivors, after adding tests)",
    )
    parser.add_argument(
        "--sqlite-only",
        action="store_true",
        help="run the database tests on SQLite only (about half the time of a database group)",
    )
    parser.add_argument(
        "--max-children",
        type=int,
        default=2 * (os.cpu_count() or 1),
        help="mutants tested at once (default: twice the cores: the worker and session tests "
        "spend much of their time waiting on timers, not computing)",
    )
    arguments = parser.parse_args()
    configured = groups()
    names = [group for name in arguments.groups for group in selected(name, configured)]
    unknown = sorted(set(names) - set(configured))
    if unknown:
        parser.error(f"unknown groups {unknown}; configured: {sorted(configured)}")
    BUILD.mkdir(parents=True, exist_ok=True)
    for name in names or list(configured):
        print(f"mutating {name} ...", flush=True)
        result = run_group(
            name,
            configured[name],
            arguments.fresh,
            arguments.mutants,
            arguments.sqlite_only,
            arguments.max_children,
        )
        (BUILD / name / "result.json").write_text(json.dumps(result, indent=1))
        print(summary_line(result), flush=True)
        write_summary(configured)


def summary_line(result: dict[str, Any]) -> str:
    counts: dict[str, int] = result["counts"]
    total = sum(counts.values())
    caught = sum(counts.get(status, 0) for status in CAUGHT)
    ratio = f"{100 * caught / total:.1f} %" if total else "-"
    minutes = f"{result['seconds'] / 60:.1f}"
    timeouts = counts.get("timeout", 0)
    survivors = len(result["survivors"])
    name = result["group"]
    databases = result.get("databases", "sqlite and postgresql")
    return (
        f"| {name} | {caught} / {total} | {ratio} | {timeouts} | {survivors} | {minutes} "
        f"| {databases} |"
    )


def write_summary(configured: dict[str, dict[str, Any]]) -> None:
    """`build/mutation/summary.md` from the latest run of every group that has one (groups may
    be run one at a time, or side by side)."""
    results = [
        json.loads(path.read_text())
        for name in configured
        if (path := BUILD / name / "result.json").is_file()
    ]
    lines = [
        "| group | caught / total | ratio | timeouts | survivors | minutes | databases |",
        "|---|---|---|---|---|---|---|",
        *(summary_line(result) for result in results),
        "",
    ]
    for result in results:
        lines += [
            f"## {result['group']}",
            "",
            json.dumps(result["counts"]),
            "",
            *result["survivors"],
            "",
        ]
    (BUILD / "summary.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
