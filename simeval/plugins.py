"""Loading user code named by an import path `package.module:attr`: the one loader behind `--model` and `--metric`.

The core imports none of our own packages this way: these are the user's modules (and installed plugins' entry
points, whose values are import paths).
"""
from __future__ import annotations

import importlib
from typing import Any

from simeval.errors import UserError


def is_import_path(spec: str) -> bool:
    """True for `package.module:attr`."""
    module, sep, attr = spec.partition(":")
    return bool(sep and module and attr)


def load_object(path: str, kind: str) -> Any:
    """The object `package.module:attr` names (attr may be dotted); UserError naming the `kind` ("predictor",
    "metric") when the module cannot be imported or lacks the attribute."""
    if not is_import_path(path):
        raise UserError(f"{kind} {path!r}: expected an import path package.module:attr")
    module_name, _, attr = path.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise UserError(f"{kind} {path!r}: cannot import module {module_name!r} ({exc})") from exc
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UserError(f"{kind} {path!r}: module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj
