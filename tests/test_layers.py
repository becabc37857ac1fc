"""The layer contracts of pyproject.toml hold, and they cover every core module (so none escapes the check)."""
from __future__ import annotations

import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

import grimp

import simeval

ROOT = Path(__file__).resolve().parents[1]
SHELL = {"simeval.app", "simeval.gym", "simeval.__main__"}


def _contracts() -> list[dict]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


def test_import_linter_contracts_are_kept():
    lint = Path(sys.executable).with_name("lint-imports")
    result = subprocess.run([str(lint)], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "broken" not in result.stdout.split("Contracts:")[-1].replace("0 broken", "")


def test_the_core_contract_lists_every_core_module():
    core = next(c for c in _contracts() if c["name"].startswith("the core"))
    modules = {f"simeval.{m.name}" for m in pkgutil.iter_modules(simeval.__path__)}
    assert set(core["source_modules"]) == modules - SHELL, "a new simeval module must be in the core list or the shell"


def test_no_two_modules_import_each_other():
    """No cycle of length 2 anywhere (acyclic_siblings checks packages; this checks every module pair)."""
    graph = grimp.build_graph("simeval", "scenarios", "predictors")
    cycles = sorted((a, b) for a in graph.modules for b in graph.find_modules_directly_imported_by(a)
                    if a < b and a in graph.find_modules_directly_imported_by(b))
    assert not cycles
