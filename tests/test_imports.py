"""Every module of app/, agents/ and games/ imports on its own, in a fresh interpreter.

Importing a module alone is what a command, a worker or a test does first; an import loop or a
module that works only once some other module was imported before it fails here, naming the
module. The modules are found by walking the package folders (nothing is imported to find
them), and imported in parallel subprocesses once per run.
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("app", "agents", "games")
IMPORT_TIMEOUT_S = 120

# The module-scoped fixture imports every module (each under IMPORT_TIMEOUT_S) inside the first
# test that asks for it: that test's budget is the whole walk's, larger than the suite default.
# All on one xdist worker (`--dist loadgroup`, the Makefile's): each worker that ran some of them
# would walk every module again.
pytestmark = [pytest.mark.timeout(900), pytest.mark.xdist_group("imports")]


def module_names() -> list[str]:
    names = []
    for package in PACKAGES:
        for path in sorted((PROJECT_ROOT / package).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            parts = list(path.relative_to(PROJECT_ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            names.append(".".join(parts))
    return names


MODULES = module_names()


def _import_alone(module: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"}
    return subprocess.run(
        [sys.executable, "-c", f"import {module}"],
        cwd=PROJECT_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=IMPORT_TIMEOUT_S,
    )


@pytest.fixture(scope="module")
def imports() -> dict[str, subprocess.CompletedProcess[str]]:
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 1)) as pool:
        return dict(zip(MODULES, pool.map(_import_alone, MODULES), strict=True))


def test_every_package_has_modules() -> None:
    for package in PACKAGES:
        assert package in MODULES
        assert any(name.startswith(f"{package}.") for name in MODULES)


@pytest.mark.parametrize("module", MODULES)
def test_module_imports_on_its_own(
    module: str, imports: dict[str, subprocess.CompletedProcess[str]]
) -> None:
    result = imports[module]
    assert result.returncode == 0, f"`import {module}` failed:\n{result.stderr[-3000:]}"
