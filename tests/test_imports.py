"""Every module imports on its own, and the light entry points stay light.

Each check runs in a fresh interpreter (a subprocess), so a module that only imports after
another one happened to be loaded first (an import cycle, a missing import hidden by test
order) fails here. The codecs are what the emulators and ``robotd base stop`` import: they
must not pull in asyncio or numba. The CLI's light commands must answer without numba's
seconds of import time (``robotd ctl`` is the operator's line, ``robotd base stop`` runs
after every death of the daemon).
"""

from __future__ import annotations

import ast
import functools
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support import ROOT

PACKAGE = ROOT / "robotd"

CODECS = ("robotd.drivers.rplidar.protocol", "robotd.drivers.kobuki.protocol")
LIGHT_COMMANDS = (["--help"], ["base", "--help"], ["ctl", "--help"], ["config", "--help"])

PROBE_MODULES = """
import importlib, json, sys
importlib.import_module(sys.argv[1])
print(json.dumps(sorted(sys.modules)))
"""

PROBE_CLI = """
import json, runpy, sys
sys.argv = ["robotd", *sys.argv[1:]]
try:
    runpy.run_module("robotd", run_name="__main__")
    code = 0
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "modules": sorted({m.split('.')[0] for m in sys.modules})}))
"""


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def all_modules() -> list[str]:
    """Every module under robotd/ by its dotted name; ``__main__`` runs the CLI when
    imported, so it is checked by running it (:func:`test_python_m_robotd_runs`)."""
    return [module_name(p) for p in sorted(PACKAGE.rglob("*.py")) if p.stem != "__main__"]


def run_probe(code: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        check=False,
    )


def is_sim(module: str) -> bool:
    return module == "robotd.sim" or module.startswith("robotd.sim.")


@functools.cache
def imported_by(module: str) -> frozenset[str]:
    """Every name in ``sys.modules`` of a fresh interpreter after importing ``module``."""
    result = run_probe(PROBE_MODULES, module)
    assert result.returncode == 0, f"import {module} failed:\n{result.stderr}"
    return frozenset(json.loads(result.stdout.splitlines()[-1]))


def loaded_modules(module: str) -> set[str]:
    """Top-level names in ``sys.modules`` of a fresh interpreter after importing ``module``."""
    return {m.split(".")[0] for m in imported_by(module)}


def test_the_module_list_is_the_tree() -> None:
    modules = all_modules()
    assert "robotd.drivers.rplidar.protocol" in modules
    assert "robotd.drivers.kobuki" in modules
    assert len(modules) == len(set(modules)) > 50


@pytest.mark.parametrize("module", all_modules())
def test_module_imports_in_a_fresh_interpreter(module: str) -> None:
    assert module.split(".")[0] in loaded_modules(module)


@pytest.mark.parametrize("module", [m for m in all_modules() if not is_sim(m)])
def test_no_daemon_module_imports_the_simulator(module: str) -> None:
    sim = sorted(m for m in imported_by(module) if is_sim(m))
    assert not sim, f"{module} imports the simulator: {sim}"


@pytest.mark.parametrize("module", CODECS)
def test_codec_imports_without_asyncio_or_numba(module: str) -> None:
    heavy = loaded_modules(module) & {"asyncio", "numba", "serial", "pydantic"}
    assert not heavy, f"{module} imports {sorted(heavy)}"


@pytest.mark.parametrize("argv", LIGHT_COMMANDS, ids=" ".join)
def test_light_command_does_not_import_numba(argv: list[str]) -> None:
    result = run_probe(PROBE_CLI, *argv)
    assert result.returncode == 0, result.stderr
    *printed, last = result.stdout.splitlines()
    outcome = json.loads(last)
    assert outcome["code"] == 0
    assert "usage: robotd" in "\n".join(printed)
    assert "numba" not in outcome["modules"]


def test_python_m_robotd_runs() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "robotd", "--version"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("robotd ")


def runtime_imports(nodes: list[ast.stmt]) -> Iterator[ast.Import | ast.ImportFrom]:
    """The imports a module can run: at import time and inside its functions (a lazy
    import is still a dependency, run when called), not those under ``if TYPE_CHECKING:``
    (never run: types only)."""
    for node in nodes:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            yield from runtime_imports(node.orelse)
        else:
            for field in ("body", "orelse", "finalbody", "handlers"):
                children = getattr(node, field, None)
                if isinstance(children, list):
                    yield from runtime_imports(children)


def import_graph() -> dict[str, set[str]]:
    """Each robotd module and the robotd modules it imports at run time (``from P import
    N`` is an import of the module P.N when there is one, else of P)."""
    paths = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py")) if p.stem != "__main__"}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found: set[str] = set()
        for node in runtime_imports(ast.parse(path.read_text(encoding="utf-8")).body):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name in paths}
                continue
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, *([node.module] if node.module else [])])
            for alias in node.names:
                full = f"{base}.{alias.name}"
                found |= {full} if full in paths else ({base} if base in paths else set())
        graph[name] = found - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while (w := stack.pop()) != v:
                component.append(w)
            if component:
                found.append(sorted([v, *component]))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_cycles_finds_a_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_import_graph_sees_robotd_imports() -> None:
    graph = import_graph()
    assert "robotd.bus" in graph["robotd.plugins"]
    assert "robotd.frames" in graph["robotd.net.peers"]  # from robotd import frames as fr
    assert "robotd.slam.likelihood" in graph["robotd.slam.scanmatch"]
    assert "robotd.net.tcp" in graph["robotd.net.peers_plugin"]  # lazy, in a method
    assert "robotd.net.peers_plugin" not in graph["robotd.net.tcp"]  # under TYPE_CHECKING


def test_no_import_cycle_among_robotd_modules() -> None:
    """No module is part of a run-time import cycle. At import time, which module of a
    cycle works depends on which one a program happened to import first; through a lazy
    import (in a function) the cycle still binds two modules that cannot be read, tested or
    moved one without the other. A type-only import (``if TYPE_CHECKING:``) is the way to
    name a caller's type."""
    assert cycles(import_graph()) == []
