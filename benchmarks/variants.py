"""docs/results.md's table of the paper's outlook (issue 14): each variant of the text and joint models beside its base
model, open loop on embedded val and closed loop in highway-env and nuScenes replay, with what it cost to train.

    python benchmarks/variants.py                         # every variant: 50 highway seeds, the whole replay set
    python benchmarks/variants.py --only text text-mtp    # some rows
    python benchmarks/variants.py --episodes 5 --replay-episodes 10 --out /tmp/quick
    python benchmarks/variants.py --checkpoint text-lora=runs/ft/lora-2000   # a row's checkpoint, trained before

Variants (VARIANTS): the decoder (CoverNet over the 77-mode set vs MTP, 10 regressed modes), the prompt (the
paper's vs one that names the 5 nearest agents: text-agents / joint-agents), the text encoder's training (frozen
MiniLM vs LoRA r = 8 vs full fine-tuning, the default profile's FinetuneStage). Each row runs the commands a user
would, each into its own folder under --out (a finished one is kept, an interrupted closed-loop run resumed):
    simeval nuscenes --model M [options] --open-loop-only --no-baselines   (trains M on first use: timed)
    simeval highway  --model M [options] --baselines --episodes 50
    simeval replay   --model M [options] --baselines
The training seconds are the checkpoint's own record (config.json: features + epochs), the budget of first use;
a variant whose checkpoint was trained before (by an earlier run, the README's main command, or `simeval train
--out DIR` given as --checkpoint ROW=DIR) reports them too.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from simeval_runs import run_simeval

# row -> (model, its options); the base rows first, each variant after the base it changes one thing of
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "text": ("text", []),
    "text-mtp": ("text", ["--decoder", "mtp"]),
    "text-agents": ("text-agents", []),
    "text-lora": ("text", ["--finetune", "lora"]),
    "text-full": ("text", ["--finetune", "full"]),
    "joint": ("joint", []),
    "joint-mtp": ("joint", ["--decoder", "mtp"]),
    "joint-agents": ("joint-agents", []),
}
WHAT = {"text": "text: CoverNet, paper's prompt, frozen MiniLM", "text-mtp": "text, MTP decoder (10 modes)",
        "text-agents": "text-agents: + 5 nearest agents", "text-lora": "text, LoRA r = 8 (stage 2)",
        "text-full": "text, full fine-tuning (stage 2)", "joint": "joint: CoverNet, frozen parts",
        "joint-mtp": "joint, MTP decoder (10 modes)", "joint-agents": "joint-agents: text part text-agents"}


def _open_loop(out: Path) -> dict:
    """The model's entry (metrics, checkpoint folder) of a `simeval nuscenes --no-baselines` run."""
    return json.loads((out / "metrics.json").read_text())["models"][0]


def _closed_loop(out: Path) -> dict:
    summaries = json.loads((out / "summary.json").read_text())["summaries"]
    return next(iter(summaries.values()))  # the model's argmax row (no baselines ran)


def _training(checkpoint: str) -> tuple[float, str]:
    """(seconds, what) of a checkpoint's training: features + epochs; a FinetuneStage's adds its frozen start's."""
    cfg = json.loads((Path(checkpoint) / "config.json").read_text())
    tr = cfg.get("training", {})
    seconds = tr.get("total_seconds", tr.get("train_seconds", 0.0))
    data = cfg.get("data", {})
    what = f"{data.get('train_samples')} samples x {tr.get('epochs')} epochs"
    return float(seconds), what


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", choices=list(VARIANTS), help="these rows only (default: all)")
    p.add_argument("--episodes", type=int, default=50, help="highway episodes per variant (seeds 0..N-1, default 50)")
    p.add_argument("--replay-episodes", type=int, help="replay episodes, a seeded sample of the set (default: all)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--checkpoint", nargs="+", default=[], metavar="ROW=DIR",
                   help="evaluate this checkpoint folder for the row instead of its cached default (trained first)")
    p.add_argument("--out", type=Path, default=Path("runs/variants"))
    a = p.parse_args()
    checkpoints = dict(item.split("=", 1) for item in a.checkpoint)
    names = a.only or list(VARIANTS)
    cap = ["--episodes", str(a.replay_episodes)] if a.replay_episodes else []
    workers = ["--workers", str(a.workers)]
    wall: dict[str, dict[str, float]] = {}
    for name in names:
        model, options = VARIANTS[name]
        base = ["--model", model, *options, *(["--checkpoint", checkpoints[name]] if name in checkpoints else [])]
        wall[name] = {
            "open": run_simeval(["nuscenes", *base, "--open-loop-only", "--no-baselines"], a.out / name / "open"),
            "highway": run_simeval(["highway", *base, "--baselines", "--episodes", str(a.episodes), *workers],
                                a.out / name / "highway"),
            "replay": run_simeval(["replay", *base, "--baselines", *cap, *workers], a.out / name / "replay"),
        }
        print(f"{name}: wall seconds {wall[name]}", file=sys.stderr, flush=True)

    header = ("| variant | train s (data) | minADE_5 | minFDE_1 | MissRate_5 | highway score | collisions | in drivable "
              "| progress | replay score | collisions | in drivable | progress |")
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for name in names:
        model = _open_loop(a.out / name / "open")
        metrics = model["metrics"]
        seconds, what = _training(model["checkpoint"])
        cells = [WHAT[name], f"{seconds:.0f} ({what})", f"{metrics['MinADEK_5']:.2f}", f"{metrics['MinFDEK_1']:.2f}",
                 f"{metrics['MissRateTopK_2_5']:.2f}"]
        for env in ("highway", "replay"):
            row = _closed_loop(a.out / name / env)
            cells += [f"{row['score']:.2f}", f"{row['collision_rate']:.0%}", f"{row['drivable_area_compliance']:.0%}",
                      f"{row['ego_progress_along_expert_route']:.2f}"]
        print("| " + " | ".join(cells) + " |")
    print(json.dumps({"wall_s": wall}), file=sys.stderr)


if __name__ == "__main__":
    main()
