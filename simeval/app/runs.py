"""Runs of many episodes: episodes.jsonl written as they finish, resume, worker processes."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

from simeval.app.episodes import EpisodeSpec, run_highway_episode



def read_episodes(path: Path) -> list[dict[str, Any]]:
    """Rows of an episodes.jsonl; a torn last line (interrupted write) is ignored."""
    rows = []
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def run_episodes(specs: Sequence[EpisodeSpec], out_path: Path, workers: int = 1, resume: bool = False,
                 progress: bool = True) -> list[dict[str, Any]]:
    """Run specs, appending each finished row to `out_path` (JSON lines) at once, in spec order.

    resume=True skips specs whose row is already in the file (torn last line dropped first).
    workers > 1 runs episodes in worker processes (forkserver); rows are written in spec order, so the file is the
    same as a serial run's. Returns every row of the file that matches a spec.
    """
    from tqdm import tqdm

    out_path.parent.mkdir(parents=True, exist_ok=True)
    done_rows = read_episodes(out_path) if resume else []
    if not resume and out_path.exists():
        out_path.unlink()
    # rewrite cleanly so a torn last line cannot corrupt what follows
    with open(out_path, "w") as fh:
        for r in done_rows:
            fh.write(json.dumps(r) + "\n")
    done = {(r["policy"], r["env"], r["action"], r["seed"]) for r in done_rows}
    todo = [s for s in specs if s.key not in done]
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="episodes", unit="ep", disable=not progress)

    def write(row: dict[str, Any]) -> None:
        with open(out_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        bar.update(1)
        bar.set_postfix_str(f"{row['policy']} seed {row['seed']}" + (" ERROR" if row.get("error") else ""))

    try:
        if workers <= 1 or len(todo) <= 1:
            for spec in todo:
                write(run_highway_episode(spec))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # forkserver: the workers fork from one clean process that imported the harness once (a plain fork
            # of a parent whose torch thread pool is running can deadlock; spawn re-imports everything per worker)
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["simeval.closed_loop", "scenarios.highway", "highway_env", "torch"])
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
                for row in pool.map(run_highway_episode, todo):
                    write(row)
    finally:
        bar.close()
    wanted = {s.key for s in specs}
    return [r for r in read_episodes(out_path) if (r["policy"], r["env"], r["action"], r["seed"]) in wanted]


