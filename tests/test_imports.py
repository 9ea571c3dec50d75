"""Every module of app/, agents/ and games/ imports on its own, in a fresh interpreter, and the
import graph between them has no circle.

Importing a module alone is what a command, a worker or a test does first; an import loop or a
module that works only once some other module was imported before it fails here, naming the
module. The modules are found by walking the package folders (nothing is imported to find
them), and imported once per run, each in a process of its own forked from a server that has
imported the third-party libraries alone (`PRELOADED`): those are most of an import's time
(torch alone about a second of CPU), and no project module is in the server, so each module's own
import, and every project module it pulls in, still runs fresh.

The graph is read from the source (`ast`): every import of a project module, at a module's top,
under `TYPE_CHECKING` or inside a function, is an arrow, and no arrows may form a circle. Imports
inside functions are only those in `DEFERRED_FOR_TORCH`, which keep torch out of the processes
that never need it (the web process above all, checked by importing it).
"""

from __future__ import annotations

import ast
import importlib
import multiprocessing
import os
import subprocess
import sys
import traceback
from dataclasses import dataclass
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


PRELOADED = (
    "numpy",
    "torch",
    "gymnasium",
    "pygame",
    "cv2",
    "av",
    "scipy.stats",
    "sqlalchemy.orm",
    "fastapi",
    "pydantic",
    "jinja2",
)
"""The third-party libraries the fork server imports before any module's process is forked."""


def _import_alone(module: str) -> str | None:
    """Import `module` in this process (one forked for it alone); its traceback if that fails."""
    try:
        importlib.import_module(module)
    except BaseException:
        return traceback.format_exc()
    return None


@pytest.fixture(scope="module")
def imports() -> dict[str, str | None]:
    """Each module's import error (None when it imported), every module in a fresh process."""
    os.environ.update(SDL_VIDEODRIVER="dummy", SDL_AUDIODRIVER="dummy")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOADED))
    with context.Pool(max(2, os.cpu_count() or 1), maxtasksperchild=1) as pool:
        pending = {module: pool.apply_async(_import_alone, (module,)) for module in MODULES}
        return {module: result.get(IMPORT_TIMEOUT_S) for module, result in pending.items()}


def test_every_package_has_modules() -> None:
    for package in PACKAGES:
        assert package in MODULES
        assert any(name.startswith(f"{package}.") for name in MODULES)


@pytest.mark.parametrize("module", MODULES)
def test_module_imports_on_its_own(module: str, imports: dict[str, str | None]) -> None:
    error = imports[module]
    assert error is None, f"`import {module}` failed:\n{error[-3000:]}"


# ---------------------------------------------------------------------------------------------
# The import graph, read from the source with `ast`: every import of a project module, at the
# top of a module, under `if TYPE_CHECKING:` or inside a function. Importing is not needed to see
# a loop, and a loop closed by an import inside a function (which the fresh interpreters above
# never run) counts as much as one at the top.


@dataclass(frozen=True)
class Import:
    importer: str
    imported: str
    line: int
    deferred: bool
    """Inside a function: it runs when the function is first called, not at import."""
    typing_only: bool
    """Under `if TYPE_CHECKING:`: only the type checker follows it."""


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _module_path(module: str) -> Path:
    path = PROJECT_ROOT.joinpath(*module.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


class _ImportReader(ast.NodeVisitor):
    """Collects a module's imports of project modules, and the other top-level packages it
    imports at its top (outside functions and `TYPE_CHECKING`)."""

    def __init__(self, module: str, modules: frozenset[str]) -> None:
        self.module = module
        self.modules = modules
        self.package = module if _module_path(module).name == "__init__.py" else module
        if _module_path(module).name != "__init__.py":
            self.package = module.rpartition(".")[0]
        self.functions = 0
        self.typing = 0
        self.imports: list[Import] = []
        self.external: set[str] = set()

    def visit_FunctionDef(self, node: ast.FunctionDef | ast.AsyncFunctionDef) -> None:
        self.functions += 1
        self.generic_visit(node)
        self.functions -= 1

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_If(self, node: ast.If) -> None:
        typing = _is_type_checking(node.test)
        self.typing += typing
        for child in node.body:
            self.visit(child)
        self.typing -= typing
        for child in node.orelse:
            self.visit(child)

    def _add(self, names: list[str], external: str, line: int) -> None:
        found = [name for name in names if name in self.modules]
        if not found and not self.functions and not self.typing:
            self.external.add(external.split(".")[0])
        for name in found:
            self.imports.append(
                Import(self.module, name, line, bool(self.functions), bool(self.typing))
            )

    def _longest_module(self, dotted: str) -> str:
        parts = dotted.split(".")
        while parts and ".".join(parts) not in self.modules:
            parts.pop()
        return ".".join(parts)

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add([self._longest_module(alias.name)], alias.name, node.lineno)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = node.module or ""
        if node.level:
            anchor = self.package.split(".")[: len(self.package.split(".")) - node.level + 1]
            base = ".".join([*anchor, *([base] if base else [])])
        names = [
            f"{base}.{alias.name}" if f"{base}.{alias.name}" in self.modules else base
            for alias in node.names
        ]
        self._add(sorted(set(names)), base, node.lineno)


@dataclass(frozen=True)
class ImportGraph:
    imports: list[Import]
    external: dict[str, set[str]]
    """Module → the other top-level packages (`torch`, `numpy`, ...) it imports at its top."""

    def loads(self, module: str) -> set[str]:
        """The project modules importing `module` runs: it and, transitively, those it imports
        at its top."""
        top = {}
        for edge in self.imports:
            if not edge.deferred and not edge.typing_only:
                top.setdefault(edge.importer, set()).add(edge.imported)
        seen, todo = set(), [module]
        while todo:
            name = todo.pop()
            if name not in seen:
                seen.add(name)
                todo += top.get(name, ())
        return seen

    def loads_torch(self, module: str) -> bool:
        return any("torch" in self.external[name] for name in self.loads(module))


def read_import_graph() -> ImportGraph:
    modules = frozenset(MODULES)
    imports: list[Import] = []
    external = {}
    for module in MODULES:
        reader = _ImportReader(module, modules)
        reader.visit(ast.parse(_module_path(module).read_text(), filename=str(module)))
        imports += [edge for edge in reader.imports if edge.imported != module]
        external[module] = reader.external
    return ImportGraph(imports, external)


def import_circles(imports: list[Import]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan), each sorted."""
    edges: dict[str, set[str]] = {}
    for edge in imports:
        edges.setdefault(edge.importer, set()).add(edge.imported)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for target in sorted(edges.get(module, ())):
            if target not in index:
                visit(target)
                low[module] = min(low[module], low[target])
            elif target in on_stack:
                low[module] = min(low[module], index[target])
        if low[module] == index[module]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == module:
                    break
            if len(group) > 1:
                circles.append(sorted(group))

    for module in sorted(edges):
        if module not in index:
            visit(module)
    return sorted(circles)


GRAPH = read_import_graph()

DEFERRED_FOR_TORCH: frozenset[tuple[str, str]] = frozenset(
    {
        ("app.demos", "agents.demonstrations"),
        ("app.policies", "agents.policy"),
        ("app.tasks.clips", "app.study.clips"),
        ("app.tasks.common", "agents.policy"),
        ("app.tasks.common", "agents.training"),
        ("app.tasks.evaluation", "agents.demonstrations"),
        ("app.tasks.evaluation", "agents.evaluate"),
        ("app.tasks.evaluation", "agents.pipelines.discrete"),
        ("app.tasks.in_time", "agents.behaviour"),
        ("app.tasks.in_time", "agents.demonstrations"),
        ("app.tasks.judge", "agents.behaviour"),
        ("app.tasks.judge", "agents.demonstrations"),
        ("app.tasks.judge", "agents.judge"),
        ("app.tasks.reproduce", "agents.pipelines.common"),
        ("app.tasks.reproduce", "agents.pipelines.discrete"),
        ("app.tasks.reproduce", "agents.pipelines.racer"),
        ("app.tasks.reproduce", "agents.policy"),
        ("app.tasks.sweep", "agents.demonstrations"),
        ("app.tasks.sweep", "agents.evaluate"),
        ("app.tasks.sweep", "agents.judge"),
        ("app.tasks.sweep", "agents.pipelines.sweep"),
        ("app.tasks.sweep", "agents.pipelines.sweep_judge"),
        ("app.tasks.themes", "agents.behaviour"),
        ("app.tasks.training", "agents.ddpg"),
        ("app.tasks.training", "agents.distill"),
        ("app.tasks.training", "agents.dqn"),
        ("app.tasks.training", "agents.gail"),
        ("app.tasks.training", "agents.judge"),
        ("app.tasks.training", "agents.pipelines.discrete"),
        ("app.tasks.training", "agents.pipelines.racer"),
        ("app.web.routes.recordings", "agents.policy"),
    }
)
"""The only imports of project modules inside functions: (importer, imported), where importing
`imported` loads torch and the importer is imported by processes that never need it (the web
process, the command line, the job parameter models). Every other import sits at the top of
its module, where an import circle cannot hide."""


def test_the_import_graph_has_no_circle() -> None:
    circles = import_circles(GRAPH.imports)
    described = []
    for circle in circles:
        ties = [
            f"  {edge.importer}:{edge.line} -> {edge.imported}"
            + (" (in a function)" if edge.deferred else "")
            + (" (TYPE_CHECKING)" if edge.typing_only else "")
            for edge in GRAPH.imports
            if edge.importer in circle and edge.imported in circle
        ]
        described.append(f"{', '.join(circle)}:\n" + "\n".join(ties))
    assert not circles, "import circles:\n" + "\n".join(described)


def test_imports_inside_functions_are_only_those_that_keep_torch_out() -> None:
    deferred = {(edge.importer, edge.imported) for edge in GRAPH.imports if edge.deferred}
    unlisted = sorted(deferred - DEFERRED_FOR_TORCH)
    assert not unlisted, f"imports inside functions not in DEFERRED_FOR_TORCH: {unlisted}"
    gone = sorted(DEFERRED_FOR_TORCH - deferred)
    assert not gone, f"DEFERRED_FOR_TORCH lists imports no function makes: {gone}"
    light = sorted(pair for pair in DEFERRED_FOR_TORCH if not GRAPH.loads_torch(pair[1]))
    assert not light, (
        f"deferred imports of modules that load no torch (import them at the top): {light}"
    )


ENGINE = "app.jobs"
ABOVE_THE_ENGINE = ("app.tasks", "app.study", "app.web", "app.play", "app.policies", "app.cli")
"""What the job queue engine never imports: the kinds are handed to it (`app.tasks.KINDS`)."""


def test_the_job_engine_imports_no_kind_and_nothing_above_it() -> None:
    upward = [
        f"{edge.importer}:{edge.line} -> {edge.imported}"
        for edge in GRAPH.imports
        if edge.importer.startswith(f"{ENGINE}.")
        and any(
            edge.imported == above or edge.imported.startswith(f"{above}.")
            for above in ABOVE_THE_ENGINE
        )
    ]
    assert not upward, f"the job engine imports from above it: {upward}"


HEAVY = ("torch", "sentence_transformers", "sklearn")
"""What the web process never loads: torch, and the `themes` extra's libraries (the comment
themes are a job's; the results page only reads them)."""


def test_the_web_process_loads_no_torch() -> None:
    assert not GRAPH.loads_torch("app.web.main")
    code = f"import sys, app.web.main; sys.exit(any(m in sys.modules for m in {HEAVY!r}))"
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=IMPORT_TIMEOUT_S,
    )
    assert result.returncode == 0, f"importing app.web.main loads {HEAVY}:\n{result.stderr[-3000:]}"
