"""Mutation testing (mutmut) of the modules where a silent bug costs data or trust.

`make mutate` (or `python tools/mutate.py [GROUP ...]`) runs each group of
`[tool.humanlike.mutation]` in pyproject.toml on its own: mutmut mutates only that group's files
(and, where the group names them, only those functions) and runs only that group's test files
against each mutant (and of those, only the tests that reach the mutated function). Each group
works in `build/mutation/<group>/`: a scratch project whose app/, agents/, games/, tests/ and
migrations/ are links to this tree and whose pyproject.toml is the group's mutmut
configuration; mutmut copies it into `build/mutation/<group>/mutants/`. The summary (killed /
total per group, the survivors, the time taken) goes to `build/mutation/summary.md`; the
survivors of a group are shown with `cd build/mutation/<group> && mutmut show <name>`.

Not part of `make test` or .ci/run: a full run takes tens of minutes (docs/mutation.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "build" / "mutation"
LINKED = ["app", "agents", "games", "tests", "migrations", "static", "alembic.ini"]
MUTMUT = Path(sys.executable).parent / "mutmut"
# Logging calls say what happened to an operator; a mutant of one changes no behaviour.
DO_NOT_MUTATE_PATTERNS = [r"^\s*log\.(debug|info|warning|exception|error)\("]


def groups() -> dict[str, dict[str, list[str]]]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return dict(config["tool"]["humanlike"]["mutation"])


def toml_list(values: list[str]) -> str:
    return "[" + ", ".join(json.dumps(value) for value in values) + "]"


def prepare(name: str, group: dict[str, list[str]]) -> Path:
    scratch = BUILD / name
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    for entry in LINKED:
        (scratch / entry).symlink_to(ROOT / entry)
    (scratch / "pyproject.toml").write_text(
        f"""[tool.mutmut]
source_paths = ["app", "agents", "games"]
only_mutate = {toml_list(group["files"])}
also_copy = ["migrations", "static", "alembic.ini"]
do_not_mutate_patterns = {toml_list(DO_NOT_MUTATE_PATTERNS)}
pytest_add_cli_args = ["-p", "no:cacheprovider", "-q"]
pytest_add_cli_args_test_selection = {toml_list(group["tests"])}
process_isolation = "forkserver"

[tool.pytest.ini_options]
timeout = 300
"""
    )
    return scratch


def run_group(name: str, group: dict[str, list[str]]) -> dict[str, object]:
    scratch = prepare(name, group)
    started = time.monotonic()
    log_path = scratch / "mutmut.log"
    with log_path.open("w") as log_file:
        subprocess.run(
            [str(MUTMUT), "run", *group.get("mutants", [])],
            cwd=scratch,
            stdout=log_file,
            stderr=subprocess.STDOUT,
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
        "survivors": sorted(m for m, s in statuses.items() if s != "killed"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("groups", nargs="*", help="groups to run (default: all)")
    names = parser.parse_args().groups
    configured = groups()
    unknown = sorted(set(names) - set(configured))
    if unknown:
        parser.error(f"unknown groups {unknown}; configured: {sorted(configured)}")
    BUILD.mkdir(parents=True, exist_ok=True)
    summary = ["| group | killed / total | ratio | survivors | minutes |", "|---|---|---|---|---|"]
    details = []
    for name in names or list(configured):
        print(f"mutating {name} ...", flush=True)
        result = run_group(name, configured[name])
        counts: dict[str, int] = result["counts"]  # type: ignore[assignment]
        total = sum(counts.values())
        killed = counts.get("killed", 0)
        ratio = f"{100 * killed / total:.1f} %" if total else "-"
        survivors: list[str] = result["survivors"]  # type: ignore[assignment]
        minutes = f"{int(result['seconds']) / 60:.1f}"  # type: ignore[call-overload]
        line = f"| {name} | {killed} / {total} | {ratio} | {len(survivors)} | {minutes} |"
        summary.append(line)
        details.append(f"## {name}\n\n{json.dumps(counts)}\n\n" + "\n".join(survivors) + "\n")
        print(line, flush=True)
        (BUILD / "summary.md").write_text("\n".join(summary) + "\n\n" + "\n".join(details))


if __name__ == "__main__":
    main()
