"""`simeval highway`: drive a predictor closed loop in highway-env beside the idm and cv baselines, same seeds.

The predictor runs once per `--select` strategy (rows `joint`, `joint[safe]`, ...), replanning at `--replan-hz`
and tracked at 10 Hz; the baselines run once.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from scenarios.highway.envs import POLICY_HZ
from simeval.app.episodes import EpisodeSpec
from simeval.app.runs import run_episodes
from simeval.app.zoo import load_predictor
from simeval.closed_loop import summarize_by_label, summary_table
from simeval.app.outputs import prepare_out, writable_folder
from simeval.app.policy import replan_every
from simeval.errors import UserError
from simeval.storage import replacing, write_json_atomic

BASELINES = ("idm", "cv")  # the default --baselines; lane-cv and lane-idm separate the tracker from the predictor
RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
SUMMARIES = ("summary.json", "summary.csv")
RESULTS = (EPISODES_FILE, RUN_FILE) + SUMMARIES  # what a run writes into --out


def policies_for(model: str, baselines: tuple[str, ...] | list[str] = BASELINES) -> list[str]:
    """The model first, then the baselines it is not itself."""
    return [model] + [b for b in dict.fromkeys(baselines) if b != model]


def selects_of(args: argparse.Namespace) -> list[str]:
    """The --select strategies, in the order given, each once."""
    return list(dict.fromkeys(getattr(args, "select", None) or ["argmax"]))


def specs_for(args: argparse.Namespace) -> list[EpisodeSpec]:
    """The episodes of a run: the model once per strategy, then each baseline once (argmax), seed by seed."""
    specs = []
    for p in policies_for(args.model, args.baselines):
        for select in (selects_of(args) if p == args.model and p != "idm" else ["argmax"]):
            specs += [EpisodeSpec(policy=p, env=args.env, seed=args.seed + i, action=args.action, video_dir=args.video,
                                  checkpoint=args.checkpoint if p == args.model else None, select=select,
                                  replan_hz=args.replan_hz, margin=args.margin, top_k=args.top_k)
                      for i in range(args.episodes)]
    return specs


def _run_settings(args: argparse.Namespace) -> dict:
    return {"env": args.env, "action": args.action, "seed": args.seed, "episodes": args.episodes,
            "policies": policies_for(args.model, args.baselines), "checkpoint": args.checkpoint, "select": selects_of(args),
            "replan_hz": args.replan_hz, "margin": args.margin, "top_k": args.top_k}


def _check_resume(out: Path, settings: dict) -> None:
    run_file = out / RUN_FILE
    if not (out / EPISODES_FILE).exists():
        raise UserError(f"--resume: no {EPISODES_FILE} in {out}; start the run without --resume")
    if run_file.exists():
        old = json.loads(run_file.read_text())
        for key in ("env", "action", "seed", "checkpoint", "replan_hz", "margin", "top_k"):
            if old.get(key) != settings.get(key):
                raise UserError(f"--resume: {out} was run with {key}={old.get(key)!r}, not {settings.get(key)!r}; "
                                f"pass the same options or a new --out")


def run(args: argparse.Namespace) -> int:
    # counts, seed and device are checked by simeval.app.cli.validate before any command runs
    if args.resume and not args.out:
        raise UserError("--resume needs --out DIR, the folder of the run to continue")
    try:
        replan_every(args.replan_hz, 1.0 / POLICY_HZ)
    except ValueError as exc:
        raise UserError(f"--replan-hz {args.replan_hz:g}: {exc}") from exc
    if not 0.0 <= args.margin <= 1.0:
        raise UserError(f"--margin {args.margin:g}: must be a probability between 0 and 1")
    if args.top_k < 1:
        raise UserError(f"--top-k {args.top_k}: must be at least 1")
    settings = _run_settings(args)
    out = prepare_out(args.out, "highway-", RESULTS, resume=args.resume, overwrite=args.overwrite)
    if args.resume:
        _check_resume(out, settings)
    if args.video:
        writable_folder(Path(args.video), "--video")

    specs = specs_for(args)
    labels = list(dict.fromkeys(s.label for s in specs))
    # fail fast on a policy that cannot be loaded or cannot drive, before any episode runs
    for name in policies_for(args.model, args.baselines):
        if name == "idm":
            continue
        option = "--model" if name == args.model else "--baselines"
        predictor = load_predictor(name, args.checkpoint if name == args.model else None)
        if getattr(predictor, "uses_future", False):
            raise UserError(f"{option} {name} needs the ground-truth future, which highway-env does not have; "
                            "use it with `simeval nuscenes`, or pick cv, idm, lane-cv, lane-idm or a trained model")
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

    summaries = summarize_by_label(rows, labels)
    title = (f"Closed loop, {args.env}, {args.episodes} episodes per policy, seeds {args.seed}..{args.seed + args.episodes - 1}, "
             f"{args.action} actions, replanning at {args.replan_hz:g} Hz, tracked at {POLICY_HZ} Hz")
    print(summary_table(summaries, title=title))
    for label, s in summaries.items():
        if "override_share" in s:
            print(f"{label}: took another mode than the arg-max at {100 * s['override_share']:.1f} % of the replanning steps")
    errors = [r for r in rows if r.get("error")]
    if errors:
        print(f"{len(errors)} episode(s) raised; their errors are in {out / EPISODES_FILE}, e.g. "
              f"{errors[0]['policy']} seed {errors[0]['seed']}: {errors[0]['error']}")
    write_json_atomic(out / "summary.json", {"settings": settings, "summaries": summaries, "wall_s": round(elapsed, 1)},
                      indent=2)
    with replacing(out / "summary.csv") as tmp, open(tmp, "w", newline="") as fh:
        keys = ["policy"] + list(dict.fromkeys(k for s in summaries.values() for k in s))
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
