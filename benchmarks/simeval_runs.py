"""The one way the benchmark scripts run the simeval CLI: each run into its own --out, kept once finished, resumed
when interrupted, timed."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

# what a run finishes by writing: a closed-loop run its summary, an open-loop run its metrics
FINISHED_FILES = {"nuscenes": "metrics.json", "highway": "summary.json", "replay": "summary.json"}
# headless rendering and the offline hub, whatever the caller's shell has
RUN_ENV = {"SDL_VIDEODRIVER": "dummy", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}


def run_simeval(args: list[str], out: Path, quiet: bool = False) -> float | None:
    """Run `simeval ARGS --out OUT` unless OUT holds the finished file of its command (FINISHED_FILES): an
    interrupted closed-loop run (its episodes.jsonl) is resumed, any other leftover in OUT is overwritten. Wall
    seconds, or None when OUT was finished before. quiet: the run's standard output is dropped (its progress bars
    and errors on stderr stay)."""
    if (out / FINISHED_FILES[args[0]]).exists():
        return None
    resume = ["--resume"] if (out / "episodes.jsonl").exists() else []
    cmd = ["simeval", *args, "--out", str(out), *resume, *(["--overwrite"] if out.exists() and not resume else [])]
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL if quiet else None, env={**os.environ, **RUN_ENV})
    return time.perf_counter() - t0
