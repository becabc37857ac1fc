"""`simeval highway`: drive a predictor closed loop in highway-env beside the idm and cv baselines, same seeds."""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from simeval.app.episodes import EpisodeSpec
from simeval.app.runs import run_episodes
from simeval.app.zoo import load_predictor
from simeval.closed_loop import summarize_by_policy, summary_table
from simeval.app.outputs import prepare_out, writable_folder
from simeval.errors import UserError
from simeval.storage import replacing, write_json_atomic

BASELINES = ("idm", "cv")
RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
SUMMARIES = ("summary.json", "summary.csv")
RESULTS = (EPISODES_FILE, RUN_FILE) + SUMMARIES  # what a run writes into --out


def policies_for(model: str) -> list[str]:
    """The model first, then the baselines it is not itself."""
    return [model] + [b for b in BASELINES if b != model]


def _run_settings(args: argparse.Namespace) -> dict:
    return {"env": args.env, "action": args.action, "seed": args.seed, "episodes": args.episodes,
            "policies": policies_for(args.model), "checkpoint": args.checkpoint}


def _check_resume(out: Path, settings: dict) -> None:
    run_file = out / RUN_FILE
    if not (out / EPISODES_FILE).exists():
        raise UserError(f"--resume: no {EPISODES_FILE} in {out}; start the run without --resume")
    if run_file.exists():
        old = json.loads(run_file.read_text())
        for key in ("env", "action", "seed", "checkpoint"):
            if old.get(key) != settings.get(key):
                raise UserError(f"--resume: {out} was run with {key}={old.get(key)!r}, not {settings.get(key)!r}; "
                                f"pass the same options or a new --out")


def run(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {args.episodes}")
    if args.workers < 1:
        raise UserError(f"--workers must be at least 1, got {args.workers}")
    if args.seed < 0:
        raise UserError(f"--seed must be 0 or more (highway-env seeds are non-negative), got {args.seed}")
    if args.resume and not args.out:
        raise UserError("--resume needs --out DIR, the folder of the run to continue")
    settings = _run_settings(args)
    out = prepare_out(args.out, "highway-", RESULTS, resume=args.resume, overwrite=args.overwrite)
    if args.resume:
        _check_resume(out, settings)
    if args.video:
        writable_folder(Path(args.video), "--video")

    policies = settings["policies"]
    specs = [EpisodeSpec(policy=p, env=args.env, seed=args.seed + i, action=args.action, video_dir=args.video,
                         checkpoint=args.checkpoint if p == args.model else None)
             for p in policies for i in range(args.episodes)]
    if args.model != "idm":
        # fail fast on a model that cannot be loaded or cannot drive, before any episode runs
        predictor = load_predictor(args.model, args.checkpoint)
        if getattr(predictor, "uses_future", False):
            raise UserError(f"--model {args.model} needs the ground-truth future, which highway-env does not have; "
                            "use it with `simeval nuscenes`, or pick cv, idm or a trained model")
    if args.overwrite:
        for name in RESULTS:
            (out / name).unlink(missing_ok=True)  # the user asked to replace the earlier run
    for name in SUMMARIES:
        (out / name).unlink(missing_ok=True)  # rewritten with the rows they summarise, at the end
    write_json_atomic(out / RUN_FILE, settings, indent=2)
    start = time.perf_counter()
    rows = run_episodes(specs, out / EPISODES_FILE, workers=args.workers, resume=args.resume,
                        retry_errors=args.retry_errors)
    elapsed = time.perf_counter() - start

    summaries = summarize_by_policy(rows, policies)
    title = f"Closed loop, {args.env}, {args.episodes} episodes per policy, seeds {args.seed}..{args.seed + args.episodes - 1}, {args.action} actions"
    print(summary_table(summaries, title=title))
    errors = [r for r in rows if r.get("error")]
    if errors:
        print(f"{len(errors)} episode(s) raised; their errors are in {out / EPISODES_FILE}, e.g. "
              f"{errors[0]['policy']} seed {errors[0]['seed']}: {errors[0]['error']}")
    write_json_atomic(out / "summary.json", {"settings": settings, "summaries": summaries, "wall_s": round(elapsed, 1)},
                      indent=2)
    with replacing(out / "summary.csv") as tmp, open(tmp, "w", newline="") as fh:
        keys = ["policy"] + list(next(iter(summaries.values())).keys())
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for p, s in summaries.items():
            w.writerow({"policy": p, **{k: (json.dumps(v) if isinstance(v, list) else v) for k, v in s.items()}})
    print(f"wrote {out / EPISODES_FILE}, {out / 'summary.json'}, {out / 'summary.csv'}"
          + (f" and videos in {args.video}" if args.video else "") + f" ({elapsed:.0f} s)")
    if errors:
        print(f"simeval highway: {len(errors)} of {len(rows)} episodes failed (exit 1)", file=sys.stderr)
        return 1
    return 0
