"""Where a command writes: the --out folder, checked before any work, one writer at a time, never holding a
half-replaced run.

`prepare_out` picks the default `runs/<timestamp>` folder or checks the given one: it must be (or become) a
writable folder, and one that already holds results of the command is refused unless the user says
`--resume` (continue it) or `--overwrite` (replace it). The run then holds the folder's writer lock (`hold_writer_lock`:
an flock the system releases when the process ends, however it ends, so no lock outlives its run); a second run
into the same folder is refused. `release_out_folders` (the CLI calls it when a command ends) lets the lock go and
removes a folder the run created and left empty.
"""
from __future__ import annotations

import fcntl
import os
import shutil
import uuid
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Sequence

from simeval.errors import UserError

LOCK_FILE = ".simeval.lock"  # in --out, held (flock) by the run writing there


@dataclass
class _HeldFolder:
    """An output folder this process writes: its lock's file descriptor, whether the run made the folder, and the
    scratch paths (staging folders) to remove when the command ends."""

    fd: int
    created: bool
    scratch: list[Path] = field(default_factory=list)


_held: dict[Path, _HeldFolder] = {}
_interrupt_note: list[str] = []  # what an interrupt of the running command leaves, and how to go on (set_interrupt_note)


def hold_writer_lock(folder: Path, option: str = "--out", created: bool = False) -> None:
    """Take `folder`'s writer lock for the rest of the command, or refuse (UserError naming the folder) when
    another run holds it; created: the run made the folder (removed again if it ends empty)."""
    key = folder.resolve()
    if key in _held:
        return
    lock = folder / LOCK_FILE
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise UserError(f"{option} {folder}: cannot write there ({exc.strerror or exc})") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip()
            os.close(fd)
            raise UserError(f"{option} {folder} is being written by another simeval run"
                            f"{f' (pid {holder})' if holder else ''}; one folder takes one run at a time: wait for it "
                            "to finish or choose another folder") from None
        except OSError:  # a file system without locks (some network mounts): written without one
            os.close(fd)
            return
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:  # not a lock file its last holder removed while we opened it
            break
        os.close(fd)
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _held[key] = _HeldFolder(fd, created)


def add_scratch(folder: Path, path: Path) -> None:
    """Remove `path` (a staging folder or file inside the locked `folder`) when the command ends, if it is still
    there (nothing when this process holds no lock on `folder`: a library call, not a command)."""
    held = _held.get(folder.resolve())
    if held is not None:
        held.scratch.append(path)


def set_interrupt_note(note: str) -> None:
    """What an interrupt of the running command leaves and how to go on (the CLI prints it after "interrupted; ")."""
    _interrupt_note[:] = [note]


def interrupt_note(resumable: bool) -> str:
    """The note of `set_interrupt_note`, or the default one (resumable: the command has --resume)."""
    if _interrupt_note:
        return _interrupt_note[0]
    return "results written so far are kept" + ("; rerun with --resume to continue" if resumable else "")


def release_out_folders() -> None:
    """End of a command: its scratch paths removed, its writer locks let go, and each folder it created that holds
    nothing (a failed start's) removed."""
    for key, held in list(_held.items()):
        for path in held.scratch:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
        (key / LOCK_FILE).unlink(missing_ok=True)  # while still held: a waiting opener sees a new file (inode check)
        os.close(held.fd)
        if held.created:
            try:
                key.rmdir()  # only when empty
            except OSError:
                pass
        del _held[key]
    _interrupt_note.clear()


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
                overwrite: bool = False, resumable: bool = True) -> Path:
    """The checked output folder of a run, its writer lock held (`hold_writer_lock`).

    out: --out, or None for runs/<prefix><timestamp> (a new folder). results: glob patterns of the files the
    command writes there; when the folder already has one, the run needs `resume` or `overwrite`.
    resumable: the command has --resume (the refusal names it only then).
    """
    if resume and overwrite:
        raise UserError("--resume continues the run in --out and --overwrite replaces it: give one of them")
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        path, i = Path("runs") / f"{prefix}{stamp}", 1
        while path.exists():
            path, i = Path("runs") / f"{prefix}{stamp}-{i}", i + 1
        return _locked(path)
    path = Path(out)
    existing = sorted(p.name for pattern in results for p in path.glob(pattern)) if path.is_dir() else []
    if existing and not (resume or overwrite):
        raise UserError(f"--out {path} already holds results ({', '.join(existing[:3])}"
                        f"{', ...' if len(existing) > 3 else ''}); pass "
                        + ("--resume to continue that run, " if resumable else "")
                        + "--overwrite to replace it, or choose another --out")
    return _locked(path)


def _locked(path: Path) -> Path:
    """`path` made a writable folder, its writer lock held (removed again at the end if the run made it and left
    it empty)."""
    created = not path.exists()
    writable_folder(path, "--out")
    hold_writer_lock(path, created=created)
    return path

