"""`simeval highway`: drive a predictor closed loop in highway-env beside the idm and cv baselines, same seeds.

The predictor runs once per `--select` strategy (rows `joint`, `joint[safe]`, ...), replanning at `--replan-hz`
and tracked at 10 Hz; the baselines run once.
"""
from __future__ import annotations

import argparse
import time

from scenarios.highway.envs import POLICY_HZ
from simeval.app.episodes import EpisodeSpec
from simeval.app.executors import executor_from_args
from simeval.app.runs import (EPISODES_FILE, TRAINED_MODEL_OPTIONS, check_closed_loop_options, open_run, report_run,
                              run_episodes, start_run, trained_model_options, trained_model_settings)
from simeval.app.zoo import load_predictor
from simeval.errors import UserError

BASELINES = ("idm", "cv")  # the default --baselines; lane-cv and lane-idm separate the tracker from the predictor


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
                                  **(trained_model_options(args) if p == args.model else {}), select=select,
                                  replan_hz=args.replan_hz, margin=args.margin, top_k=args.top_k,
                                  metrics=tuple(args.metric))
                      for i in range(args.episodes)]
    return specs


def _run_settings(args: argparse.Namespace) -> dict:
    return {"env": args.env, "action": args.action, "seed": args.seed, "episodes": args.episodes,
            "policies": policies_for(args.model, args.baselines), **trained_model_settings(args),
            "select": selects_of(args),
            "replan_hz": args.replan_hz, "margin": args.margin, "top_k": args.top_k, "metrics": list(args.metric)}


def run(args: argparse.Namespace) -> int:
    # counts, seed and device are checked by simeval.app.cli.validate before any command runs
    check_closed_loop_options(args, 1.0 / POLICY_HZ)
    settings = _run_settings(args)
    out = open_run(args, "highway-", settings, same=("env", "action", "seed", *TRAINED_MODEL_OPTIONS, "replan_hz",
                                                          "margin", "top_k"))
    specs = specs_for(args)
    labels = list(dict.fromkeys(s.label for s in specs))
    # fail fast on a policy that cannot be loaded or cannot drive, before any episode runs
    for name in policies_for(args.model, args.baselines):
        if name == "idm":
            continue
        option = "--model" if name == args.model else "--baselines"
        predictor = load_predictor(name, **(trained_model_options(args) if name == args.model else {}))
        if getattr(predictor, "uses_future", False):
            raise UserError(f"{option} {name} needs the ground-truth future, which highway-env does not have; "
                            "use it with `simeval nuscenes` or `simeval replay`, or pick cv, idm, lane-cv, lane-idm or a trained model")
    start_run(args, out, settings)
    start = time.perf_counter()
    with executor_from_args(args) as executor:
        rows = run_episodes(specs, out / EPISODES_FILE, executor, resume=args.resume, retry_errors=args.retry_errors,
                            envs_per_worker=args.envs_per_worker)
    title = (f"Closed loop, {args.env}, {args.episodes} episodes per policy, seeds {args.seed}..{args.seed + args.episodes - 1}, "
             f"{args.action} actions, replanning at {args.replan_hz:g} Hz, tracked at {POLICY_HZ} Hz")
    return report_run("highway", rows, labels, out, settings, title, time.perf_counter() - start, args.video)
