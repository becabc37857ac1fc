"""How the closed-loop scores depend on the replanning rate and the tracker: every policy at 2 / 5 / 10 Hz, in
highway-env and in nuScenes log replay (replay with each tracker, `simeval` and nuPlan's `lqr`; highway-env keeps its
own vehicle), the table of docs/results.md's "Replanning rate and tracker".

    python benchmarks/replan_sensitivity.py                                  # 4 highway seeds, 16 replay episodes
    python benchmarks/replan_sensitivity.py --highway-episodes 4 --replay-episodes 6 --out /tmp/quick
    python benchmarks/replan_sensitivity.py --table-only                     # print what --out holds so far
    python benchmarks/replan_sensitivity.py --time-main-command 2 10         # the README command's replay, 2 vs 10 Hz

Runs the `simeval highway` / `simeval replay` commands a user would, one folder per (environment, rate, tracker,
group) under --out, resumed when rerun (`--resume`; a folder with its summary.json is done): replay with the
`simeval` tracker, highway, replay with `lqr`, each at 2 and 10 Hz, then 5 Hz, so a partial table exists early; per
setting the rule-based baselines' run (lane-cv, lane-idm, cv and, in replay, log) and then one run per learned model
(the cached default checkpoints of --models, each into its own folder, so a model added later, or a rerun with
`--no-baselines --models text image --hz 5 10 --envs replay`, fills only its own cells; --hz / --trackers pick the columns to run).
Every run of an environment drives the same episodes (highway seeds 0..N-1; replay the seeded sample of N of the
set, seed 0). Policies the rate cannot change run once, at 2 Hz: highway-env's `idm` (it
ignores the plan) and replay's `log-exact` (the ego placed on its logged poses). Each cell: the mean score, its
bootstrap 95 % interval (the run's summary.json) and the run's episodes per minute (wall time of the whole run,
pool start included, over every episode it drove: the policies of a run share one figure). The table is
printed and written to --out/sensitivity.md and --out/sensitivity.json.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from simeval_runs import run_simeval

RATES_HZ = (2, 5, 10)
RUN_ORDER_HZ = (2, 10, 5)  # the default and nuPlan's rate first, so a partial table answers the question
RUN_ORDER_SETTINGS = (("replay", "simeval"), ("highway", None), ("replay", "lqr"))  # the shortest episodes first
TRACKERS = ("simeval", "lqr")
LEARNED = ("joint", "text", "image")
BASELINES = {"highway": ("lane-cv", "lane-idm", "cv"), "replay": ("lane-cv", "log", "lane-idm", "cv")}
RATE_FREE = {"highway": "idm", "replay": "log-exact"}  # policies whose driving no replanning rate changes


def trackers(env: str) -> tuple[str | None, ...]:
    """The trackers of an environment; highway-env has no tracker choice (None: its own vehicle)."""
    return TRACKERS if env == "replay" else (None,)


def settings(env: str) -> list[tuple[int, str | None]]:
    """(rate [Hz], tracker) of an environment's columns, in the table's order."""
    return [(hz, tracker) for tracker in trackers(env) for hz in RATES_HZ]


def folder(out: Path, env: str, hz: int, tracker: str | None, group: str) -> Path:
    """The run folder of a setting's group (baselines, or a learned model): OUT/ENV/<HZ>hz[-TRACKER]/GROUP."""
    return out / env / column_name(hz, tracker) / group


def column_name(hz: int, tracker: str | None) -> str:
    return f"{hz}hz" + (f"-{tracker}" if tracker else "")


def planned_runs(out: Path, envs: list[str], models: list[str], highway_n: int, replay_n: int,
                 workers: int, envs_per_worker: int, rates_hz=RATES_HZ,
                 replay_trackers=TRACKERS, baselines: bool = True) -> list[tuple[Path, list[str]]]:
    """(folder, simeval command line) of every run, in the order they run: per RUN_ORDER_SETTINGS 2 Hz and 10 Hz (the
    default against nuPlan's rate), then 5 Hz of each, of `rates_hz` and, in replay, `replay_trackers` only; within a
    setting the baselines' run (unless not `baselines`) before one run per learned model of `models`, in their order."""
    def base_cmd(env: str, hz: int, tracker: str | None) -> list[str]:
        n = highway_n if env == "highway" else replay_n
        together = max(1, min(envs_per_worker, -(-n // workers)))  # every worker gets a task of each policy
        return [env, "--episodes", str(n), "--replan-hz", str(hz), *(["--tracker", tracker] if tracker else []),
                "--workers", str(workers), "--envs-per-worker", str(together)]

    runs: list[tuple[Path, list[str]]] = []
    order = ([(hz, env, tracker) for env, tracker in RUN_ORDER_SETTINGS for hz in RUN_ORDER_HZ[:2]]
             + [(hz, env, tracker) for hz in RUN_ORDER_HZ[2:] for env, tracker in RUN_ORDER_SETTINGS])
    for hz, env, tracker in order:
        if env not in envs or hz not in rates_hz or (tracker is not None and tracker not in replay_trackers):
            continue
        first, *rest = BASELINES[env]
        extra = [RATE_FREE[env]] if hz == RATES_HZ[0] and tracker in (None, TRACKERS[0]) else []
        if baselines:
            runs.append((folder(out, env, hz, tracker, "baselines"),
                         [*base_cmd(env, hz, tracker), "--model", first, "--baselines", *rest, *extra]))
        runs += [(folder(out, env, hz, tracker, model), [*base_cmd(env, hz, tracker), "--model", model, "--baselines"])
                 for model in models]
    return runs


def collect(out: Path, runs: list[tuple[Path, list[str]]]) -> dict:
    """{env: {column: {policy: cell}}} from the finished runs' summary.json and --out/walls.json."""
    walls = json.loads((out / "walls.json").read_text()) if (out / "walls.json").exists() else {}
    table: dict[str, dict[str, dict[str, dict]]] = {}
    for path, cmd in runs:
        summary_file = path / "summary.json"
        if not summary_file.exists():
            continue
        env, column = path.parent.parent.name, path.parent.name
        summary = json.loads(summary_file.read_text())
        episodes = sum(s["episodes"] for s in summary["summaries"].values())
        wall = walls.get(str(path.relative_to(out)), summary.get("wall_s"))
        per_min = episodes / wall * 60 if wall else None
        for policy, s in summary["summaries"].items():
            table.setdefault(env, {}).setdefault(column, {})[policy] = {
                "score": s["score"], "ci95": s["score_ci95"], "episodes": s["episodes"], "errors": s["errors"],
                "collision_rate": s["collision_rate"], "episodes_per_min": per_min,
                "shared_with": sorted(summary["summaries"]) if len(summary["summaries"]) > 1 else []}
    return table


def markdown(table: dict, highway_n: int, replay_n: int) -> str:
    """One markdown table per environment: a row per policy, a column per (rate, tracker)."""
    lines = []
    for env, columns in table.items():
        names = [column_name(hz, tr) for hz, tr in settings(env) if column_name(hz, tr) in columns]
        policies = list(dict.fromkeys([*LEARNED, *BASELINES[env], RATE_FREE[env]]))
        policies = [p for p in policies if any(p in columns[c] for c in names)]
        size = f"seeds 0..{highway_n - 1} of highway-fast-v0" if env == "highway" else \
            f"a seeded sample (seed 0) of {replay_n} of the val car episodes, log agents, 8 s"
        lines += [f"{env}: {size}; score (95 % CI) [episodes/min]", "",
                  "| Policy | " + " | ".join(c.replace("hz", " Hz").replace("-", ", ") for c in names) + " |",
                  "|---|" + "---|" * len(names)]
        for p in policies:
            cells = []
            for c in names:
                cell = columns[c].get(p)
                if cell is None:
                    cells.append("same" if p == RATE_FREE[env] else "")
                    continue
                lo, hi = cell["ci95"]
                rate = f" [{cell['episodes_per_min']:.1f}]" if cell["episodes_per_min"] else ""
                err = f" ({cell['errors']} errors)" if cell["errors"] else ""
                cells.append(f"{cell['score']:.2f} ({lo:.2f}-{hi:.2f}){rate}{err}")
            lines.append(f"| {p} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def time_main_command(rates_hz: list[float], rounds: int) -> list[tuple[float, str, float]]:
    """Seconds of the README main command's closed-loop part (`simeval nuscenes --model joint`: joint and `log` on
    the first NUSCENES_REPLAY_EPISODES replay episodes of val, all stepped together in this process, as
    `simeval.app.replay.replay_table` does) at each rate, alternated over `rounds`; the predictor loaded before (the
    command's open-loop part loads it). Returns (rate, policy, seconds) per run."""
    from simeval.app.commands.nuscenes import NUSCENES_REPLAY_EPISODES
    from simeval.app.replay import ReplaySpec
    from simeval.app.request import ModelRequest
    from simeval.app.runs import run_specs
    from simeval.app.zoo import load_predictor, open_source
    from simeval.gym.replay import replay_starts

    tokens = replay_starts(open_source(None, None, "val"), NUSCENES_REPLAY_EPISODES)
    load_predictor(ModelRequest("joint"))
    times = []
    for _ in range(rounds):
        for hz in rates_hz:
            for policy in ("joint", "log"):
                specs = [ReplaySpec(ModelRequest(policy), tok, replan_hz=hz) for tok in tokens]
                t0 = time.perf_counter()
                run_specs(specs, envs_per_worker=len(specs))
                times.append((hz, policy, time.perf_counter() - t0))
                print(f"main command's replay, {policy} at {hz:g} Hz: {times[-1][2]:.1f} s", flush=True)
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--highway-episodes", type=int, default=4, help="highway seeds 0..N-1 per policy (default 4)")
    p.add_argument("--replay-episodes", type=int, default=16,
                   help="replay episodes per policy, a seeded sample of the val set (default 16 of the 111)")
    p.add_argument("--envs", nargs="+", default=["highway", "replay"], choices=["highway", "replay"])
    p.add_argument("--models", nargs="*", default=list(LEARNED), help="learned models (default joint text image)")
    p.add_argument("--hz", nargs="+", type=int, default=list(RATES_HZ), choices=RATES_HZ,
                   help="the rates to run (default 2 5 10; the table shows every finished cell)")
    p.add_argument("--trackers", nargs="+", default=list(TRACKERS), choices=TRACKERS,
                   help="replay's trackers to run (default simeval lqr)")
    p.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                   help="run the baselines' cells (--no-baselines: the learned models' only)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--envs-per-worker", type=int, default=4,
                   help="episodes each worker steps together, predicted in one batch (default 4; fewer when "
                   "that would leave a worker idle)")
    p.add_argument("--out", type=Path, default=Path("runs/replan-sensitivity"))
    p.add_argument("--table-only", action="store_true", help="run nothing: print the table of what --out holds")
    p.add_argument("--time-main-command", nargs="*", type=float, metavar="HZ",
                   help="run nothing else: time the README main command's closed-loop part (joint and log on its "
                   "16 replay episodes) at these rates (default 2 10), alternated over --rounds")
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args(argv)
    if a.time_main_command is not None:
        time_main_command(a.time_main_command or [2.0, 10.0], a.rounds)
        return 0
    runs = planned_runs(a.out, a.envs, a.models, a.highway_episodes, a.replay_episodes, a.workers, a.envs_per_worker,
                        a.hz, a.trackers, a.baselines)
    # the table: every finished cell under --out, of whatever run filled it
    every_run = planned_runs(a.out, ["highway", "replay"], list(dict.fromkeys([*LEARNED, *a.models])),
                             a.highway_episodes, a.replay_episodes, a.workers, a.envs_per_worker)
    a.out.mkdir(parents=True, exist_ok=True)
    walls_file = a.out / "walls.json"
    if not a.table_only:
        for path, cmd in runs:
            wall = run_simeval(cmd, path, quiet=True)
            if wall is not None:
                walls = json.loads(walls_file.read_text()) if walls_file.exists() else {}
                walls[str(path.relative_to(a.out))] = wall
                walls_file.write_text(json.dumps(walls, indent=1))
                done = sum((q / "summary.json").exists() for q, _ in runs)
                print(f"  {path.relative_to(a.out)}: {wall:.0f} s ({done}/{len(runs)} runs done)", file=sys.stderr)
                (a.out / "sensitivity.md").write_text(markdown(collect(a.out, every_run), a.highway_episodes,
                                                                a.replay_episodes))
    table = collect(a.out, every_run)
    text = markdown(table, a.highway_episodes, a.replay_episodes)
    (a.out / "sensitivity.md").write_text(text)
    (a.out / "sensitivity.json").write_text(json.dumps(table, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
