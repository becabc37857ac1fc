"""The layer contracts of pyproject.toml hold, they cover every core module (so none escapes the check), and no
core module imports our packages by name at run time (an edge import-linter cannot see)."""
from __future__ import annotations

import ast
import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

import grimp
import pytest

import simeval

ROOT = Path(__file__).resolve().parents[1]
SHELL = {"simeval.app", "simeval.gym", "simeval.__main__"}


def _importlinter() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]


def _contracts() -> list[dict]:
    return _importlinter()["contracts"]


def _core_files() -> list[Path]:
    """Every .py file of the modules the core contract lists (a package: all files below it)."""
    core = next(c for c in _contracts() if c["name"].startswith("the core"))
    files = []
    for module in core["source_modules"]:
        path = ROOT.joinpath(*module.split("."))
        files += sorted(path.rglob("*.py")) if path.is_dir() else [path.with_suffix(".py")]
    return files


def _literal_prefix(node: ast.expr) -> str | None:
    """The text a string argument starts with: a literal, or an f-string's leading literal part; None otherwise."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        head = node.values[0] if node.values else None
        return head.value if isinstance(head, ast.Constant) and isinstance(head.value, str) else ""
    return None


def hidden_imports(source: str, packages: tuple[str, ...]) -> list[str]:
    """Calls `importlib.import_module(...)`, `import_module(...)` or `__import__(...)` in `source` whose first
    argument is a string literal or f-string that names one of `packages` (the package or a module in it):
    "line: text" of each. A name computed at run time (the user-plugin loader's path) is not one of ours."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.Call) and node.args):
            continue
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
        if name not in ("import_module", "__import__"):
            continue
        prefix = _literal_prefix(node.args[0])
        if prefix is not None and any(prefix == p or prefix.startswith(p + ".") for p in packages):
            found.append(f"{node.lineno}: {ast.unparse(node)}")
    return found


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


@pytest.mark.parametrize("source, hidden", [
    ('import importlib\nscenarios = importlib.import_module("scenarios")', True),  # the old simeval/checks.py
    ('from importlib import import_module\nimport_module("predictors.lane")', True),
    ('__import__(f"scenarios.{name}")', True),
    ('import importlib\nimportlib.import_module(f"{user_module}")', False),  # a user's path given at run time
    ('import importlib\nimportlib.import_module(module_name)', False),  # simeval/predictor.py's plugin loader
    ('import importlib\nimportlib.import_module("numpy")', False),
    ('import importlib\nimportlib.import_module("scenarios_of_mine")', False),
])
def test_hidden_imports_are_recognised(source, hidden):
    assert bool(hidden_imports(source, ("simeval", "scenarios", "predictors"))) == hidden


def test_the_core_imports_none_of_our_packages_by_name():
    packages = tuple(_importlinter()["root_packages"])
    files = _core_files()
    assert ROOT / "simeval" / "checks.py" in files and ROOT / "simeval" / "representations" / "__init__.py" in files
    found = {str(f.relative_to(ROOT)): hits for f in files if (hits := hidden_imports(f.read_text(), packages))}
    assert not found, f"the core reaches our packages through a run-time import the contracts cannot see: {found}"
