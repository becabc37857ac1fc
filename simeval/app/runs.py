"""Runs of many episodes: episodes.jsonl written as they finish, resume, worker processes."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Sequence

from simeval.app.episodes import EpisodeSpec, row_key, run_highway_episode
from simeval.closed_loop import row_label
from simeval.storage import write_atomic


ROW_KEYS = ("policy", "env", "action", "seed")  # what every episode row holds; with `select`, its key (row_key)


def read_episodes(path: Path, warn: bool = False) -> list[dict[str, Any]]:
    """Rows of an episodes.jsonl; damaged lines (a torn last line from an interrupted write, or anything that is
    not a JSON object with the episode keys) are skipped, and with `warn` reported on stderr by line number."""
    rows: list[dict[str, Any]] = []
    if not path.exists():
        return rows
    damaged: list[int] = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            damaged.append(number)
            continue
        if not isinstance(row, dict) or not all(k in row for k in ROW_KEYS):
            damaged.append(number)
            continue
        rows.append(row)
    if damaged and warn:
        shown = ", ".join(map(str, damaged[:10])) + (", ..." if len(damaged) > 10 else "")
        print(f"simeval: {path}: skipped {len(damaged)} damaged line(s) (line {shown}); "
              "their episodes run again", file=sys.stderr)
    return rows


def _stop_workers(pool) -> None:
    """Terminate a process pool's workers now, then the forkserver and resource tracker they came from.

    ProcessPoolExecutor.shutdown would wait for the running episodes; an interrupted run must end at once and
    leave no child process. The forkserver and resource tracker would outlive the workers otherwise.
    """
    from multiprocessing import forkserver, resource_tracker

    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(timeout=5)
    forkserver._forkserver._stop()
    resource_tracker._resource_tracker._stop()


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def run_episodes(specs: Sequence[EpisodeSpec], out_path: Path, workers: int = 1, resume: bool = False,
                 progress: bool = True, retry_errors: bool = False) -> list[dict[str, Any]]:
    """Run specs, appending each finished row to `out_path` (JSON lines) at once, in spec order.

    resume=True skips specs whose row is already in the file (damaged lines dropped and reported first);
    retry_errors=True also runs again the specs whose row recorded an error.
    workers > 1 runs episodes in worker processes (forkserver); rows are written in spec order, so the file is the
    same as a serial run's. Returns every row of the file that matches a spec.
    """
    from tqdm import tqdm

    out_path.parent.mkdir(parents=True, exist_ok=True)
    done_rows = read_episodes(out_path, warn=True) if resume else []
    if retry_errors:
        done_rows = [r for r in done_rows if not r.get("error")]
    # rewritten atomically, so a damaged line cannot corrupt what follows and a crash here loses nothing
    write_atomic(out_path, "".join(json.dumps(r) + "\n" for r in done_rows))
    done = {row_key(r) for r in done_rows}
    todo = [s for s in specs if s.key not in done]
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="episodes", unit="ep", disable=not progress)

    def write(row: dict[str, Any]) -> None:
        with open(out_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        bar.update(1)
        bar.set_postfix_str(f"{row_label(row['policy'], row.get('select'))} seed {row['seed']}" + (" ERROR" if row.get("error") else ""))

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
            ctx.set_forkserver_preload(["simeval.app.episodes", "scenarios.highway", "highway_env", "torch"])
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
            try:
                for row in pool.map(run_highway_episode, todo):
                    write(row)
            except BaseException:  # interrupted (SIGINT / SIGTERM) or failed: leave no process behind
                _stop_workers(pool)
                raise
            pool.shutdown()
    finally:
        bar.close()
    wanted = {s.key for s in specs}
    return [r for r in read_episodes(out_path) if row_key(r) in wanted]


