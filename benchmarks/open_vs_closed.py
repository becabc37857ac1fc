"""docs/results.md's open- vs closed-loop measurement (issue 23 item 6): every predictor open loop on embedded val and
closed loop in highway-env and nuScenes replay on the same episodes, then one `simeval compare` of all the runs.

    python benchmarks/open_vs_closed.py                                  # every row, in ROWS order (resumable)
    python benchmarks/open_vs_closed.py --only rules image text joint    # some rows
    python benchmarks/open_vs_closed.py --compare-only                   # `simeval compare` of the finished rows

Rows (ROWS, cheapest first): `rules` (cv, lane-cv, lane-idm, driven once; idm, log and oracle run beside them but
are no points of the question: idm and log have no open-loop row, oracle is left out with --exclude), the cached
default image / text / joint models, the text variants that train a head over the same cached MiniLM features
(`--modes 415|2206`, `--head linear`: seconds; `--decoder mtp`: minutes, the devkit's MTPLoss), then those with new
features (text-discrete, text-agents, joint-agents), an image part that trains (image-* and joint-*: minutes an
epoch on a loaded 2-core machine) or a text encoder that trains (text-lora, text-full). A row whose settings the closed-loop commands
cannot name (--modes, --head) evaluates its cached checkpoint by folder (`simeval.app.zoo.ensure_trained`: what
`simeval train` without --out trains; a joint model's parts are the image and text rows of the same settings); the
others are the commands' first-use defaults. Each row runs, each into OUT/<row>/<step> (a finished one kept, an
interrupted closed-loop run resumed), in passes: every row's open loop, then every row's replay, then highway:
    simeval nuscenes --model M [options] --no-baselines --open-loop-only [--limit N]
    simeval highway  --model M [options] --baselines --episodes E --workers W          (seeds 0..E-1)
    simeval replay   --model M [options] --baselines --episodes R --seed 0 --workers W (a seeded sample)
and at the end (over the finished runs of the rows whose open loop finished; a variant is renamed from its model's
name to its row's; each environment compares the predictors it has)
    simeval compare OUT/*/open* OUT/*/highway OUT/*/replay --rename OUT/<row> M <row> ... --exclude oracle
Wall seconds of every step go into OUT/wall.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from simeval_runs import run_simeval

HIGHWAY_RULES = ("lane-cv", "lane-idm", "cv", "idm")  # one highway run: the model lane-cv, then its baselines
REPLAY_RULES = ("lane-cv", "lane-idm", "cv", "log")  # one replay run, likewise
EXCLUDED = ("oracle",)  # simeval nuscenes --model lane-cv's baseline row: the ground truth's endpoint, no policy


@dataclass(frozen=True)
class Row:
    """A learned predictor of the measurement.

    model:   simeval's --model.
    what:    the row in words.
    options: the commands' options beside it, for a default checkpoint they train on first use (--finetune lora).
    train:   the settings of a checkpoint the commands cannot name but by its folder (--modes, --head, --decoder of
             `simeval train`): `simeval.app.zoo.ensure_trained`'s keywords; the row evaluates that cached
             checkpoint (trained first when missing; a joint model's parts, the image and text rows of the same
             settings, with it). None: the commands' default for `model` and `options`.
    train_options: `simeval train` options that no cached folder is keyed by (--epochs): the row evaluates
             `simeval train --model M OPTIONS --out OUT/checkpoints/<row>`.
    """

    model: str
    what: str
    options: tuple[str, ...] = ()
    train: dict[str, Any] | None = None
    train_options: tuple[str, ...] = ()


ROWS: dict[str, Row] = {
    "image": Row("image", "image: CoverNet over the 77-mode set, EfficientNet-Lite0"),
    "text": Row("text", "text: CoverNet over the 77-mode set, the paper's prompt, frozen MiniLM"),
    "joint": Row("joint", "joint: CoverNet over both frozen parts"),
    "text-415": Row("text", "text, --modes 415 (the 310-mode greedy cover, eps 4 m)", train={"modes": 415}),
    "text-linear": Row("text", "text, --head linear", train={"head": "linear"}),
    "text-linear-415": Row("text", "text, --head linear --modes 415", train={"head": "linear", "modes": 415}),
    # shorter training (the best of the first epochs on the selection split): the same features, a weaker model
    "text-e3": Row("text", "text, --epochs 3", train_options=("--epochs", "3")),
    "text-e10": Row("text", "text, --epochs 10", train_options=("--epochs", "10")),
    "joint-e1": Row("joint", "joint, --epochs 1 (the default parts)", train_options=("--epochs", "1")),
    "joint-e3": Row("joint", "joint, --epochs 3 (the default parts)", train_options=("--epochs", "3")),
    "joint-e2": Row("joint", "joint, --epochs 2 (the default parts)", train_options=("--epochs", "2")),
    "joint-b32": Row("joint", "joint, --batch-size 32 (the default parts)", train_options=("--batch-size", "32")),
    "text-mtp-e10": Row("text", "text, --decoder mtp --epochs 10 (MTPLoss: ~20 s an epoch loaded)",
                        train_options=("--decoder", "mtp", "--epochs", "10")),
    # a 1065-mode head: ~1 min an epoch on the loaded machine
    "text-2206": Row("text", "text, --modes 2206 (the 1065-mode greedy cover, eps 2 m)", train={"modes": 2206}),
    "text-linear-2206": Row("text", "text, --head linear --modes 2206", train={"head": "linear", "modes": 2206}),
    "text-mtp": Row("text", "text, --decoder mtp (10 regressed modes)", options=("--decoder", "mtp")),
    "text-discrete": Row("text-discrete", "text-discrete: the discretized prompt"),
    "text-agents": Row("text-agents", "text-agents: + the 5 nearest agents"),
    "joint-agents": Row("joint-agents", "joint-agents: CoverNet over the image and text-agents parts"),
    # an image model's last block trains at every epoch: minutes, where a head over cached features takes seconds
    "image-415": Row("image", "image, --modes 415", train={"modes": 415}),
    "joint-415": Row("joint", "joint, --modes 415 (its parts image-415, text-415)", train={"modes": 415}),
    "image-linear": Row("image", "image, --head linear", train={"head": "linear"}),
    "joint-linear": Row("joint", "joint, --head linear (its parts image-linear, text-linear)", train={"head": "linear"}),
    "image-mtp": Row("image", "image, --decoder mtp", options=("--decoder", "mtp")),
    "joint-mtp": Row("joint", "joint, --decoder mtp (its parts image-mtp, text-mtp)", options=("--decoder", "mtp")),
    "text-lora": Row("text", "text, --finetune lora (r = 8, stage 2)", options=("--finetune", "lora")),
    "text-full": Row("text", "text, --finetune full (stage 2)", options=("--finetune", "full")),
}
RULES = "rules"


def _checkpoint(name: str, out: Path) -> list[str]:
    """The --checkpoint of a row with `train` settings (its cached folder) or `train_options` (its folder under
    OUT/checkpoints), trained first when missing (an interrupted `simeval train` resumed); [] else."""
    row = ROWS[name]
    if row.train is not None:
        from simeval.app.zoo import ensure_trained  # torch and the dataset: only for a row that needs them

        return ["--checkpoint", str(ensure_trained(row.model, **row.train))]
    if not row.train_options:
        return []
    folder = out / "checkpoints" / name
    config = folder / "config.json"
    if not (config.exists() and json.loads(config.read_text()).get("training", {}).get("finished")):
        cmd = ["simeval", "train", "--model", row.model, *row.train_options, "--out", str(folder),
               *(["--resume"] if folder.exists() else [])]
        print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True)
    return ["--checkpoint", str(folder)]


STEPS = ("open", "replay", "highway")  # the order of the passes: every row's open loop and replay before any highway
# (a learned highway episode costs ~4 replay episodes: when time runs out, replay has the most predictors)


def _runs(name: str, out: Path, sizes: argparse.Namespace) -> dict[str, list[tuple[list[str], Path]]]:
    """{step: the (simeval arguments, folder) of a row's runs}."""
    highway = ["highway", "--episodes", str(sizes.highway_episodes), "--workers", str(sizes.workers)]
    replay = ["replay", "--episodes", str(sizes.replay_episodes), "--seed", "0", "--workers", str(sizes.workers)]
    open_loop = ["nuscenes", "--open-loop-only", *(["--limit", str(sizes.limit)] if sizes.limit else [])]
    if name == RULES:  # cv and oracle are lane-cv's open-loop baselines
        return {"open": [([*open_loop, "--model", "lane-cv"], out / name / "open"),
                         ([*open_loop, "--model", "lane-idm", "--no-baselines"], out / name / "open-lane-idm")],
                "highway": [([*highway, "--model", HIGHWAY_RULES[0], "--baselines", *HIGHWAY_RULES[1:]],
                             out / name / "highway")],
                "replay": [([*replay, "--model", REPLAY_RULES[0], "--baselines", *REPLAY_RULES[1:]],
                            out / name / "replay")]}
    row = ROWS[name]
    model = ["--model", row.model, *row.options, *_checkpoint(name, out)]
    return {"open": [([*open_loop, *model, "--no-baselines"], out / name / "open")],
            "highway": [([*highway, *model, "--baselines"], out / name / "highway")],
            "replay": [([*replay, *model, "--baselines"], out / name / "replay")]}


FINISHED = {"open": "metrics.json", "open-lane-idm": "metrics.json", "highway": "summary.json", "replay": "summary.json"}


def finished_runs(names: list[str], out: Path) -> list[Path]:
    """The rows' finished run folders, for the rows whose open loop finished (a closed-loop run alone is no point)."""
    return [out / n / f for n in names if (out / n / "open" / FINISHED["open"]).exists()
            for f in FINISHED if (out / n / f / FINISHED[f]).exists()]


def compare_command(names: list[str], out: Path, bootstrap: int) -> list[str]:
    """The one `simeval compare` of the rows' finished runs, each variant renamed from its model to its row."""
    runs = finished_runs(names, out)
    renamed = [n for n in names if n != RULES and ROWS[n].model != n and out / n / "open" in runs]
    renames = [a for n in renamed for a in ("--rename", str(out / n), ROWS[n].model, n)]
    excludes = [a for e in EXCLUDED for a in ("--exclude", e)]
    return ["simeval", "compare", *map(str, runs), *renames, *excludes, "--bootstrap", str(bootstrap), "--out",
            str(out / "compare"), "--overwrite"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                epilog="rows: " + "; ".join([f"{RULES}: cv, lane-cv, lane-idm (+ idm, log, oracle "
                                                             "beside them, not compared)"]
                                                            + [f"{n}: {r.what}" for n, r in ROWS.items()]))
    p.add_argument("--only", nargs="+", choices=[RULES, *ROWS], help="these rows only (default: all, in this order)")
    p.add_argument("--highway-episodes", type=int, default=8, help="highway-fast-v0 seeds 0..N-1 (default 8)")
    p.add_argument("--replay-episodes", type=int, default=16,
                   help="replay episodes: a seed-0 sample of the val car episodes, the same for every row (default 16)")
    p.add_argument("--limit", type=int, help="open-loop samples (default: all 1,703 embedded val samples)")
    p.add_argument("--workers", type=int, default=2, help="closed-loop worker processes (default 2)")
    p.add_argument("--bootstrap", type=int, default=1000, help="simeval compare's resamples (default 1000)")
    p.add_argument("--steps", nargs="+", choices=STEPS, default=list(STEPS),
                   help="these passes only, in this order (default: open replay highway)")
    p.add_argument("--compare-only", action="store_true", help="run no row: compare the finished ones")
    p.add_argument("--out", type=Path, default=Path("runs/open-vs-closed"))
    a = p.parse_args()
    names = a.only or [RULES, *ROWS]
    wall_file = a.out / "wall.json"
    for step in [] if a.compare_only else a.steps:
        for name in names:
            for args, folder in _runs(name, a.out, a)[step]:
                seconds = run_simeval(args, folder)
                if seconds:  # read again: another driver of other --only rows may have written it meanwhile
                    wall = json.loads(wall_file.read_text()) if wall_file.exists() else {}
                    wall[str(folder.relative_to(a.out))] = round(seconds, 1)
                    wall_file.write_text(json.dumps(wall, indent=2))
    every = [RULES, *ROWS]
    left = [str(f.relative_to(a.out)) for f in (a.out / n / s for n in every for s in STEPS)
            if not (f / FINISHED[f.name]).exists()]
    if left:
        print(f"not finished, not compared: {', '.join(left)}", file=sys.stderr)
    cmd = compare_command(every, a.out, a.bootstrap)
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True)


if __name__ == "__main__":
    main()
