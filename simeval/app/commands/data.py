"""`simeval data generate|stats`: write the embedded-style nuScenes dataset, or print dataset and prompt statistics."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nuscenes.eval.prediction.splits import get_prediction_challenge_split
from tqdm import tqdm

from scenarios.embedded.generate import DEFAULT_SCENES, generate_dataset, plan_scenes
from scenarios.nuscenes import SPLITS, default_split, open_split
from simeval.app.executors import executor_from_args
from simeval.app.outputs import set_interrupt_note, writable_folder
from simeval.errors import UserError
from simeval.geometry import bezier_fit_error, fit_cubic_bezier
from simeval.report import format_table
from simeval.representations import (bezier_prompt_from_controls, discretized_prompt, nearest_agents, prompt_lanes,
                                     prompt_stats)
from simeval.scene import FUTURE_S
from simeval.storage import staging_folder, swap_folder
from simeval.textmodel import minilm_path
from simeval.storage import json_text

SPEED_BINS_MPS = (0.0, 0.5, 2.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, np.inf)  # [m/s] future mean-speed histogram
DISTILBERT = "distilbert-base-uncased"
PROMPT_CONTEXT_TOKENS = 512  # [tokens] the encoders' context length: longer prompts are truncated
STATS_NEIGHBOURS = (3, 5, 10)  # [agents] the Bézier prompt's lengths are also reported with this many neighbours


def neighbours_prompt_name(neighbours: int) -> str:
    """The stats' name of the Bézier prompt with `neighbours` nearest agents ("bezier" without any)."""
    return f"bezier+{neighbours}-agents" if neighbours else "bezier"


def run(args) -> int:
    action = getattr(args, "data_command", None)
    if action == "generate":
        return _generate(args)
    if action == "stats":
        return _stats(args)
    raise UserError("choose an action: `simeval data generate --out DIR` or `simeval data stats`")


# --------------------------------------------------------------------------- generate

def _generate(args) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; give a folder to write the dataroot into")
    try:
        plan_scenes(args.scenes or DEFAULT_SCENES, args.version)
    except ValueError as exc:
        raise UserError(f"--scenes: {exc}") from exc
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise UserError(f"--out {out} is not empty (a dataroot there would be overwritten); pass --overwrite to "
                        "replace the files this command writes, or give an empty or new folder")
    target = out.resolve()  # the dataset is written beside it, then takes its place whole
    writable_folder(target.parent, "--out's parent folder")
    start = time.perf_counter()
    as_before = f"{out} is as it was before the command (a dataset takes its place whole, only when complete)"
    set_interrupt_note(f"{as_before}; run the command again")
    with staging_folder(target) as staged, executor_from_args(args) as executor:
        try:
            generate_dataset(staged, scenes=args.scenes, seed=args.seed, version=args.version,
                             map_logs=executor.map_or_raise)
        except OSError as exc:  # the disk full, say: the staging folder goes
            raise UserError(f"--out {out}: writing the dataset failed ({exc.strerror or exc}); {as_before}") from exc
        swap_folder(staged, target, keep_others=True)  # files of the earlier folder the dataset does not write stay
    took = time.perf_counter() - start
    samples = {r["token"] for r in json.loads((out / args.version / "sample.json").read_text())}
    scenes = len(json.loads((out / args.version / "scene.json").read_text()))
    print(f"wrote {args.scenes or DEFAULT_SCENES} scenes ({args.version}: {scenes} of them in the tables, all in the "
          f"split file; seed {args.seed}) to {out} in {took:.1f} s")
    rows = []
    for split in SPLITS:
        tokens = get_prediction_challenge_split(split, str(out))
        rows.append([split, str(len(tokens)), str(sum(t.split("_")[1] in samples for t in tokens))])
    print(format_table(["split", "prediction tokens", "in the tables"], rows))
    return 0


# --------------------------------------------------------------------------- stats

@dataclass(frozen=True)
class SplitCount:
    """Scenes, keyframes (samples) and prediction tokens of one challenge split, as far as the tables hold them."""

    split: str
    scenes: int  # scenes of the tables that hold its tokens
    samples: int  # their keyframes
    tokens: int  # its tokens whose samples are in the tables
    missing: int  # its tokens whose samples the tables lack (v1.0-mini: every split but mini_train / mini_val)


def split_counts(source) -> list[SplitCount]:
    """Per challenge split: the scenes that hold its tokens, their keyframes, the tokens, the tokens not there."""
    nusc = source.nusc
    sample_scene = {r["token"]: r["scene_token"] for r in nusc.sample}
    out = []
    for split in SPLITS:
        tokens = get_prediction_challenge_split(split, str(source.dataroot))
        present = [t for t in tokens if t.split("_")[1] in sample_scene]
        scenes = {sample_scene[t.split("_")[1]] for t in present}
        samples = sum(nusc.get("scene", s)["nbr_samples"] for s in scenes)
        out.append(SplitCount(split, len(scenes), samples, len(present), len(tokens) - len(present)))
    return out


def _tokenizers() -> list[tuple[str, object]]:
    """The default tokenizer (all-MiniLM-L6-v2, shipped offline) and DistilBERT's when it is in the local cache."""
    from transformers import AutoTokenizer

    out = []
    try:
        out.append(("all-MiniLM-L6-v2", AutoTokenizer.from_pretrained(str(minilm_path()))))
    except (OSError, FileNotFoundError) as exc:
        raise UserError(f"cannot load the default tokenizer: {exc}") from exc
    try:
        out.append((DISTILBERT, AutoTokenizer.from_pretrained(DISTILBERT, local_files_only=True)))
    except (OSError, ValueError):
        pass  # not downloaded: only the default tokenizer is reported
    return out


def _stats(args) -> int:
    split = default_split(args.split, args.dataroot, args.version)
    source = open_split(args.dataroot, args.version, split)
    tokens = source.tokens
    if args.limit is not None:  # (>= 1: simeval.app.cli.validate)
        # spread over the split: consecutive tokens come from one scene and would describe only that one
        tokens = [tokens[i] for i in np.unique(np.linspace(0, len(tokens) - 1, min(args.limit, len(tokens))).astype(int))]
    stats = dataset_stats(source, split, tokens)
    if args.json:
        print(json_text(stats))  # strict JSON: null where a statistic is undefined
    else:
        print_stats(stats)
    return 0


def dataset_stats(source, split: str, tokens: list[str]) -> dict:
    """The statistics `simeval data stats` prints, JSON-ready: the split counts, prompt token lengths per
    tokenizer and prompt kind (the Bézier prompt also with STATS_NEIGHBOURS nearest agents: `neighbours_prompt_name`),
    the Bézier fit error of the prompt lanes and the speed histogram of the futures over `tokens` of `split` (None
    where no scene has a lane or a future)."""
    counts = (0, *STATS_NEIGHBOURS)
    bez: dict[int, list[str]] = {n: [] for n in counts}
    disc, errors, speeds = [], [], []
    for tok in tqdm(tokens, desc=f"scenes {split}", unit="scene", leave=False):
        scene = source.scene(tok)
        current, outgoing = prompt_lanes(scene)  # the lanes the prompt fits, one cubic each
        current_ctrl = fit_cubic_bezier(current) if current is not None else None
        outgoing_ctrls = [fit_cubic_bezier(points) for points in outgoing]
        for n in counts:  # bezier_prompt(scene, neighbours=n), the lanes fitted once
            bez[n].append(bezier_prompt_from_controls(scene.target, current_ctrl, outgoing_ctrls,
                                                      agents=nearest_agents(scene, n) if n else None))
        disc.append(discretized_prompt(scene))
        lanes = ([(current, current_ctrl)] if current is not None else []) + list(zip(outgoing, outgoing_ctrls))
        errors += [bezier_fit_error(points, ctrl) for points, ctrl in lanes]
        if scene.future_xy is not None:
            path = np.vstack([[0.0, 0.0], scene.future_xy])
            speeds.append(float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum() / FUTURE_S))
    prompt_tokens: dict[str, dict] = {}
    for name, tokenizer in _tokenizers():
        kinds = [(neighbours_prompt_name(n), bez[n]) for n in counts] + [("discretized", disc)]
        for kind, prompts in kinds:
            st = prompt_stats(prompts, tokenizer, max_length=PROMPT_CONTEXT_TOKENS)
            prompt_tokens.setdefault(name, {})[kind] = {"mean": st.mean_tokens, "median": st.median_tokens,
                                                        "max": st.max_tokens, "truncated_share": st.truncated_fraction}
    fit = None
    if errors:
        err = np.array(errors)  # (N, 2) per lane: max, mean distance [m]
        fit = {"lanes": len(err), "mean": float(err[:, 0].mean()), "p50": float(np.percentile(err[:, 0], 50)),
               "p99": float(np.percentile(err[:, 0], 99)), "max": float(err[:, 0].max()),
               "mean_point_distance": float(err[:, 1].mean())}
    speed = None
    if speeds:
        v = np.array(speeds)
        counts, _ = np.histogram(v, bins=SPEED_BINS_MPS)
        speed = {"scenes": len(v), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max()),
                 "histogram": [{"from": lo, "to": hi if np.isfinite(hi) else None, "scenes": int(n)}
                               for lo, hi, n in zip(SPEED_BINS_MPS[:-1], SPEED_BINS_MPS[1:], counts)]}
    return {"dataroot": str(source.dataroot), "version": source.version, "split": split,
            "split_tokens": len(source), "analysed_tokens": len(tokens),
            "splits": {c.split: {"scenes": c.scenes, "samples": c.samples, "tokens": c.tokens, "missing": c.missing}
                       for c in split_counts(source)},
            "prompt_tokens": prompt_tokens, "prompt_context_tokens": PROMPT_CONTEXT_TOKENS,
            "bezier_fit_error_m": fit, "future_speed_mps": speed}


def print_stats(stats: dict) -> None:
    """`dataset_stats` as readable tables."""
    print(f"dataset: {stats['dataroot']} ({stats['version']}), split {stats['split']}: {stats['split_tokens']} "
          "prediction tokens")
    print(format_table(["split", "scenes", "samples", "prediction tokens", "not in the tables"],
                       [[name, str(c["scenes"]), str(c["samples"]), str(c["tokens"]), str(c["missing"])]
                        for name, c in stats["splits"].items()]))
    print(f"\nprompt lengths over {stats['analysed_tokens']} scenes (tokens incl. [CLS]/[SEP]; truncated = longer "
          f"than {stats['prompt_context_tokens']}):")
    print(format_table(["tokenizer", "prompt", "mean", "median", "max", "truncated"],
                       [[name, kind, f"{st['mean']:.0f}", f"{st['median']:.0f}", str(st["max"]),
                         f"{100 * st['truncated_share']:.1f} %"]
                        for name, kinds in stats["prompt_tokens"].items() for kind, st in kinds.items()]))
    fit = stats["bezier_fit_error_m"]
    if fit:
        print(f"\nBezier fit error over {fit['lanes']} prompt lanes (current + each outgoing map lane), per-lane maximum "
              f"distance: mean {fit['mean']:.3f} m, median {fit['p50']:.3f} m, p99 {fit['p99']:.3f} m, max "
              f"{fit['max']:.3f} m; mean distance over the lane points {fit['mean_point_distance']:.3f} m")
    speed = stats["future_speed_mps"]
    if speed:
        print(f"\nmean speed of the 6 s futures [m/s] over {speed['scenes']} scenes: median {speed['median']:.1f}, "
              f"90th percentile {speed['p90']:.1f}, max {speed['max']:.1f}")
        print(format_table(["speed [m/s]", "scenes", "share"],
                           [[f"{b['from']:g}-{b['to']:g}" if b["to"] is not None else f">{b['from']:g}", str(b["scenes"]),
                             f"{100 * b['scenes'] / speed['scenes']:.1f} %"] for b in speed["histogram"]]))
