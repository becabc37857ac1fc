"""Writing files so that a crash or an interrupt never leaves half of one, and the content hashes that key caches.

Every result, checkpoint and cache file of simeval is written through `replacing(path)`: the data go to a
temporary name beside the target, which is renamed over it only when complete (a rename is atomic on one
file system), so a reader sees the old file or the new one, never a torn one.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np


@contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it replaces `path`, on an exception it is removed."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write text or bytes to `path` through a temporary file (see `replacing`); returns the path."""
    with replacing(path) as tmp:
        if isinstance(data, bytes):
            tmp.write_bytes(data)
        else:
            tmp.write_text(data)
    return Path(path)


def finite_json(obj: Any) -> Any:
    """`obj` with every NaN or infinite float (in dicts, lists and tuples, at any depth) replaced by None: JSON has
    no NaN, and a bare `NaN` token is refused by strict readers (JavaScript, jq, Go), so undefined values are null."""
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


def json_text(obj: Any, **dumps_options: Any) -> str:
    """`json.dumps` of `finite_json(obj)`, strict: what simeval writes is valid JSON, never a bare NaN."""
    return json.dumps(finite_json(obj), allow_nan=False, **dumps_options)


def write_json_atomic(path: str | Path, obj: Any, **dumps_options: Any) -> Path:
    """`json_text(obj, **dumps_options)` + a newline, written atomically."""
    return write_atomic(path, json_text(obj, **dumps_options) + "\n")


def sha256_hex(*parts: str | bytes, length: int = 16) -> str:
    """sha256 of the parts, concatenated, as the first `length` hex digits (str parts are UTF-8)."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() if isinstance(p, str) else p)
    return h.hexdigest()[:length]


def file_sha256_hex(path: str | Path, length: int = 16) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks, as the first `length` hex digits."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:length]
