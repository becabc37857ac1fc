"""Loading user code named by an import path `package.module:attr`: the one loader behind `--model` and `--metric`.

The core imports none of our own packages this way: these are the user's modules (and installed plugins' entry
points, whose values are import paths). Import paths resolve from the working folder as under `python -m simeval`:
the `simeval` console script does not put the working folder on `sys.path` (its own folder, the environment's
bin/, is first there), so `load_object` puts it first, as `python -m` does, and `simeval nuscenes --model
my_models:make` finds `my_models.py` in the folder it runs from.
"""
from __future__ import annotations

import importlib
import os
import sys
from typing import Any

from simeval.errors import UserError


def is_import_path(spec: str) -> bool:
    """True for `package.module:attr`."""
    module, sep, attr = spec.partition(":")
    return bool(sep and module and attr)


def working_folder_importable() -> None:
    """Put the working folder first on `sys.path` unless it is there already (as "" or its path), as `python -m`
    does; worker processes started afterwards inherit it."""
    cwd = os.getcwd()
    if not any(isinstance(entry, str) and os.path.abspath(entry) == cwd for entry in sys.path):  # "" is cwd too
        sys.path.insert(0, cwd)


def load_object(path: str, kind: str) -> Any:
    """The object `package.module:attr` names (attr may be dotted); UserError naming the `kind` ("predictor",
    "metric") when the module cannot be imported or lacks the attribute."""
    if not is_import_path(path):
        raise UserError(f"{kind} {path!r}: expected an import path package.module:attr")
    module_name, _, attr = path.partition(":")
    working_folder_importable()
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise UserError(f"{kind} {path!r}: cannot import module {module_name!r} ({exc})") from exc
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UserError(f"{kind} {path!r}: module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj
