"""The README's closed-loop tables: highway-env and nuScenes replay for the learned models and the baselines,
and whether the open-loop ranking predicts the closed-loop one (Spearman rank correlation of minADE_5 and score).

    python benchmarks/closed_loop_tables.py                      # 50 highway seeds, the whole replay set
    python benchmarks/closed_loop_tables.py --episodes 5 --replay-episodes 10 --out /tmp/quick

Runs the `simeval` commands a user would (each into its own folder under --out, resumed when rerun):
    simeval nuscenes --model M --open-loop-only               (minADE_5 of every model)
    simeval highway --model joint --select argmax safe --baselines lane-cv lane-idm idm cv --episodes 50
    simeval highway --model text|image --select argmax safe --baselines --episodes 50
    simeval replay  --model joint --select argmax safe --baselines log lane-idm lane-cv cv
    simeval replay  --model text|image --select argmax safe --baselines
then prints both tables and the rank correlations (argmax rows; models with an open-loop minADE_5).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

LEARNED = ("joint", "text", "image")
HIGHWAY_BASELINES = ("lane-cv", "lane-idm", "idm", "cv")
REPLAY_BASELINES = ("log", "lane-idm", "lane-cv", "cv")
OPEN_LOOP = LEARNED + ("lane-cv", "lane-idm", "cv")  # idm has no open-loop prediction, log is the ground truth


def _simeval(args: list[str], out: Path) -> float:
    """Run `simeval ARGS --out OUT` (resumed when OUT holds an earlier run); wall seconds."""
    resume = ["--resume"] if (out / "episodes.jsonl").exists() else []
    if (out / "metrics.json").exists():
        return 0.0
    cmd = ["simeval", *args, "--out", str(out), *resume]
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    return time.perf_counter() - t0


def _summaries(out: Path) -> dict[str, dict]:
    return json.loads((out / "summary.json").read_text())["summaries"]


def _min_ade5(out: Path) -> float:
    return json.loads((out / "metrics.json").read_text())["models"][0]["metrics"]["MinADEK_5"]


def spearman(xs: list[float], ys: list[float]) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(xs, ys).statistic)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=50, help="highway episodes per policy (seeds 0..N-1, default 50)")
    p.add_argument("--replay-episodes", type=int, help="replay episodes per policy (default: the whole set)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("runs/closed-loop-tables"))
    a = p.parse_args()
    common = ["--workers", str(a.workers), "--select", "argmax", "safe"]
    wall: dict[str, float] = {}
    for m in OPEN_LOOP:
        wall[f"nuscenes {m}"] = _simeval(["nuscenes", "--model", m, "--open-loop-only"], a.out / "open" / m)
    for m in LEARNED:
        base = list(HIGHWAY_BASELINES) if m == LEARNED[0] else []
        wall[f"highway {m}"] = _simeval(["highway", "--model", m, "--episodes", str(a.episodes), *common, "--baselines", *base],
                                        a.out / "highway" / m)
    for m in LEARNED:
        base = list(REPLAY_BASELINES) if m == LEARNED[0] else []
        cap = ["--episodes", str(a.replay_episodes)] if a.replay_episodes else []
        wall[f"replay {m}"] = _simeval(["replay", "--model", m, *cap, *common, "--baselines", *base], a.out / "replay" / m)

    from simeval.closed_loop import summary_table

    ade = {m: _min_ade5(a.out / "open" / m) for m in OPEN_LOOP}
    for env in ("highway", "replay"):
        rows: dict[str, dict] = {}
        for m in LEARNED:
            rows.update(_summaries(a.out / env / m))
        print(summary_table(rows, title=f"{env} ({rows[LEARNED[0]]['episodes']} episodes per policy)",
                            with_log=env == "replay"))
        both = [m for m in OPEN_LOOP if m in rows]
        rho = spearman([ade[m] for m in both], [-rows[m]["score"] for m in both])
        print(f"{env}: Spearman rank correlation of minADE_5 (low is good) and score (high is good) over "
              f"{', '.join(both)}: {rho:+.2f} (+1: the open-loop ranking is the closed-loop ranking)")
        print("minADE_5: " + ", ".join(f"{m} {ade[m]:.2f}" for m in both) + "\n")
    print("wall seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in wall.items() if v))


if __name__ == "__main__":
    main()
