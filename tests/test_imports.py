"""Every module imports on its own, and the light entry points stay light.

Each check runs in a fresh interpreter (a subprocess), so a module that only imports after
another one happened to be loaded first (an import cycle, a missing import hidden by test
order) fails here. The codecs are what the emulators and ``robotd base stop`` import: they
must not pull in asyncio or numba. The CLI's light commands must answer without numba's
seconds of import time (``robotd ctl`` is the operator's line, ``robotd base stop`` runs
after every death of the daemon).
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys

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


def all_modules() -> list[str]:
    """Every module under robotd/ by its dotted name; ``__main__`` runs the CLI when
    imported, so it is checked by running it (:func:`test_python_m_robotd_runs`)."""
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__main__":
            continue
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names.append(".".join(parts))
    return names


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
