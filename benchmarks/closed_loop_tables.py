"""The closed-loop tables of docs/results.md: highway-env and nuScenes replay for the learned models and the baselines,
and whether the open-loop ranking predicts the closed-loop one (`simeval compare` of the runs: Kendall's tau and
Spearman's rho of each open-loop metric with the score, with intervals and permutation p-values).

    python benchmarks/closed_loop_tables.py                      # 50 highway seeds, the whole replay set
    python benchmarks/closed_loop_tables.py --replay-sample 40     # the other replay rows on 40 of the episodes
    python benchmarks/closed_loop_tables.py --episodes 5 --replay-episodes 10 --out /tmp/quick

Runs the `simeval` commands a user would (each into its own folder under --out, resumed when rerun), the
defaults first, timed (docs/results.md's budgets: `simeval highway --episodes 50` <= 10 min, `simeval replay` <= 5 min):
    simeval nuscenes --model M --open-loop-only               (minADE_5 of every model)
    simeval highway --episodes 50                             (joint, idm, cv)
    simeval highway --model joint --select safe --baselines lane-cv lane-idm --episodes 50
    simeval highway --model text|image --select argmax safe --baselines --episodes 50
    simeval replay                                            (joint, log, lane-idm, cv; the whole episode set)
    simeval replay  --model joint --select safe --baselines lane-cv
    simeval replay  --model text|image --select argmax safe --baselines
then prints both tables, and runs `simeval compare` over every folder (argmax rows of the models with an open-loop
row; --out/compare/compare.json).
"""
from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

from simeval_runs import run_simeval

LEARNED = ("joint", "text", "image")
OPEN_LOOP = LEARNED + ("lane-cv", "lane-idm", "cv")  # idm has no open-loop prediction, log is the ground truth


def _min_ade5(out: Path, model: str) -> float:
    """The model's minADE_5 in its run's metrics.json (whose cv and oracle rows come first)."""
    models = json.loads((out / "metrics.json").read_text())["models"]
    return next(m for m in models if m["method"] == model)["metrics"]["MinADEK_5"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=50, help="highway episodes per policy (seeds 0..N-1, default 50)")
    p.add_argument("--replay-episodes", type=int, help="replay episodes of `simeval replay` (default: the whole set)")
    p.add_argument("--replay-sample", type=int, help="replay episodes of the other replay runs, a seeded sample of the "
                   "set (default: the whole set); the replay table compares every row on the episodes they share")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("runs/closed-loop-tables"))
    a = p.parse_args()
    workers = ["--workers", str(a.workers)]
    both = ["--select", "argmax", "safe"]
    n = ["--episodes", str(a.episodes)]
    cap = ["--episodes", str(a.replay_episodes)] if a.replay_episodes else []
    sample = ["--episodes", str(a.replay_sample)] if a.replay_sample else cap
    runs = {  # folder -> the simeval command line
        "highway/default": ["highway", *n],
        "highway/joint-safe": ["highway", "--model", "joint", "--select", "safe", "--baselines", "lane-cv", "lane-idm", *n],
        "highway/text": ["highway", "--model", "text", *both, "--baselines", *n],
        "highway/image": ["highway", "--model", "image", *both, "--baselines", *n],
        "replay/default": ["replay", *cap],
        "replay/joint-safe": ["replay", "--model", "joint", "--select", "safe", "--baselines", "lane-cv", *sample],
        "replay/text": ["replay", "--model", "text", *(both if not a.replay_sample else []), "--baselines", *sample],
        "replay/image": ["replay", "--model", "image", *(both if not a.replay_sample else []), "--baselines", *sample],
    }
    wall: dict[str, float] = {}
    for m in OPEN_LOOP:
        wall[f"nuscenes {m}"] = run_simeval(["nuscenes", "--model", m, "--open-loop-only"], a.out / "open" / m)
    for folder, cmd in runs.items():
        wall[folder] = run_simeval(cmd + workers, a.out / folder)

    from simeval.app.runs import read_episodes
    from simeval.closed_loop import row_label, summarize_by_label, summary_table

    ade = {m: _min_ade5(a.out / "open" / m, m) for m in OPEN_LOOP}
    print("minADE_5: " + ", ".join(f"{m} {ade[m]:.2f}" for m in OPEN_LOOP) + "\n")
    for env in ("highway", "replay"):
        episodes = [r for folder in runs if folder.startswith(env) for r in read_episodes(a.out / folder / "episodes.jsonl")]
        # every row on the episodes all of them ran (replay runs may be seeded samples of the set)
        per_label: dict[str, set] = {}
        for r in episodes:
            per_label.setdefault(row_label(r["policy"], r.get("select")), set()).add(r.get("token") or r["seed"])
        shared = set.intersection(*per_label.values())
        episodes = [r for r in episodes if (r.get("token") or r["seed"]) in shared]
        rows = summarize_by_label(episodes, list(per_label))
        print(summary_table(rows, title=f"{env} ({len(shared)} episodes per policy)", with_log=env == "replay") + "\n")
    # the rank statistics over every run (the open-loop runs share cv and oracle, with the same values)
    subprocess.run(["simeval", "compare", *(str(a.out / "open" / m) for m in OPEN_LOOP),
                    *(str(a.out / folder) for folder in runs), "--exclude", "log", "--out", str(a.out / "compare"),
                    "--overwrite"], check=True)
    print("wall seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in wall.items() if v))


if __name__ == "__main__":
    main()
