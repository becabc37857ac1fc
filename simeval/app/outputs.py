"""Where a command writes: the --out folder, checked before any work, and never holding a half-replaced run.

`prepare_out` picks the default `runs/<timestamp>` folder or checks the given one: it must be (or become) a
writable folder, and one that already holds results of the command is refused unless the user says
`--resume` (continue it) or `--overwrite` (replace it).
"""
from __future__ import annotations

import uuid
from datetime import datetime
from pathlib import Path
from typing import Sequence

from simeval.errors import UserError


def writable_folder(path: Path, option: str) -> Path:
    """`path` created if missing and probed for writing; UserError naming `option` when it cannot be."""
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".simeval-write-test-{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"{option} {path}: cannot write there ({exc.strerror or exc})") from exc
    return path


def prepare_out(out: str | None, prefix: str, results: Sequence[str], resume: bool = False,
                overwrite: bool = False) -> Path:
    """The checked output folder of a run.

    out: --out, or None for runs/<prefix><timestamp> (a new folder). results: glob patterns of the files the
    command writes there; when the folder already has one, the run needs `resume` or `overwrite`.
    """
    if resume and overwrite:
        raise UserError("--resume continues the run in --out and --overwrite replaces it: give one of them")
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        path, i = Path("runs") / f"{prefix}{stamp}", 1
        while path.exists():
            path, i = Path("runs") / f"{prefix}{stamp}-{i}", i + 1
        return writable_folder(path, "--out")
    path = Path(out)
    existing = sorted(p.name for pattern in results for p in path.glob(pattern)) if path.is_dir() else []
    if existing and not (resume or overwrite):
        raise UserError(f"--out {path} already holds results ({', '.join(existing[:3])}"
                        f"{', ...' if len(existing) > 3 else ''}); pass --resume to continue that run, "
                        "--overwrite to replace it, or choose another --out")
    return writable_folder(path, "--out")

