"""Where simeval keeps what it generates and trains: the user cache folder."""
from __future__ import annotations

import os
from pathlib import Path

from simeval.errors import UserError


def cache_dir() -> Path:
    """$SIMEVAL_HOME, else ~/.cache/simeval; created on first use (UserError when it cannot be written)."""
    env = os.environ.get("SIMEVAL_HOME")
    root = Path(env or Path.home() / ".cache" / "simeval")
    where = f"SIMEVAL_HOME {root}" if env else f"the cache folder {root}"
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{where}: cannot create it ({exc.strerror or exc}); set SIMEVAL_HOME to a writable folder") from exc
    if not os.access(root, os.W_OK | os.X_OK):
        raise UserError(f"{where}: not writable; set SIMEVAL_HOME to a writable folder")
    return root
