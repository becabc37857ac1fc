"""Where simeval keeps what it generates and trains: the user cache folder."""
from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """$SIMEVAL_HOME, else ~/.cache/simeval; created on first use."""
    root = Path(os.environ.get("SIMEVAL_HOME") or Path.home() / ".cache" / "simeval")
    root.mkdir(parents=True, exist_ok=True)
    return root
