"""The embedded default dataset: generated once into the user cache folder and reused by every command."""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from scenarios.embedded.generate import GENERATOR_VERSION, VERSION, generate_dataset
from simeval.paths import cache_dir
from simeval.storage import staging_folder

DEFAULT_SEED = 0
_DONE_MARKER = ".complete"


def embedded_root(seed: int = DEFAULT_SEED) -> Path:
    """Where the embedded dataset for `seed` lives (keyed by the generator version)."""
    return cache_dir() / "data" / f"embedded-v{GENERATOR_VERSION}-seed{seed}"


def default_dataroot(seed: int = DEFAULT_SEED, progress: bool = True, workers: int | None = None) -> tuple[Path, str]:
    """(dataroot, version) of the embedded dataset, generating it on first use.

    Generation writes into a temporary folder beside the target and renames it when complete, so an
    interrupted run leaves nothing half-written behind and a concurrent run simply wins or loses the rename.
    workers: processes generating it (None: the CPU cores, at most 4; the same bytes for any count).
    """
    root = embedded_root(seed)
    if (root / _DONE_MARKER).exists():
        return root, VERSION
    root.parent.mkdir(parents=True, exist_ok=True)
    with staging_folder(root) as tmp:
        if progress:
            print(f"simeval: generating the embedded nuScenes-format dataset into {root} (once) ...", file=sys.stderr,
                  flush=True)
        generate_dataset(tmp, seed=seed, workers=workers)
        (tmp / _DONE_MARKER).write_text("ok\n")
        try:
            os.replace(tmp, root)
        except OSError:
            if not (root / _DONE_MARKER).exists():
                # a stale, incomplete folder from an older crash: replace it
                shutil.rmtree(root, ignore_errors=True)
                os.replace(tmp, root)
    return root, VERSION
