"""The `simeval` command line: argument parsing and dispatch to `simeval.app.commands.<name>.run`."""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import traceback
from datetime import datetime
from pathlib import Path

from predictors.kinds import KINDS as TRAINABLE
from predictors.kinds import AGENTS_PROMPT_NEIGHBOURS, DECODER_NAMES, HEAD_NAMES, MTP_MODES, PRECISION_NAMES, PROFILE_NAMES
from predictors.kinds import FINETUNE_MODES, LORA_ALPHA, LORA_RANK, LORA_TARGETS
from predictors.trajectory_sets import EPSILON_TO_MODES
from scenarios.embedded.generate import GENERATED_VERSIONS, MINI_VERSION
from scenarios.embedded.generate import VERSION as GENERATED_VERSION
from scenarios.highway.envs import ACTION_SPACES, ENV_NAMES
from scenarios.highway.envs import VIDEO_VIEWS as HIGHWAY_VIDEO_VIEWS
from scenarios.nuscenes_format import SPLITS
from simeval.app.executors import BACKENDS, DEFAULT_BACKEND, DEFAULT_WORKERS, IN_PROCESS_BACKEND
from simeval.app.interrupts import INTERRUPTED_EXIT, interrupts_raised
from simeval.app.outputs import interrupt_note, release_out_folders
from simeval.app.policy import DEFAULT_REPLAN_HZ, SELECT_STRATEGIES, TRACKERS
from simeval.birdseye import VIDEO_VIEWS
from simeval.compare import BOOTSTRAP_RESAMPLES, EXACT_MAX_PREDICTORS, PERMUTATIONS
from simeval.errors import UserError
from simeval.gym.replay import (AGENT_MODES, DEFAULT_EGO_CATEGORIES, EGO_CATEGORIES, EPISODE_S, MOVING_M, START_SPACING_S,
                                STARTS_PER_SCENE, TARGETS_PER_START)
from simeval.paths import cache_dir
from simeval.predictor import names as predictor_names
from simeval.scenario_types import SCENARIO_TYPES

MODE_CHOICES = sorted(EPSILON_TO_MODES.values())  # 64, 415, 2206: the official set sizes


def finite_float(text: str) -> float:
    """argparse type of a float option: a finite number (inf and nan are usage errors, refused before any work)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
    return value


MAX_HIGHWAY_EPISODES = 100_000  # per policy: every episode's spec and row header are built up front, ~0.4 kB each (~130 MB for
#                                 100,000 episodes of the three default policies; 10**9 would grow memory for hours)


def scenario_type_names(text: str) -> tuple[str, ...]:
    """argparse type of --scenario-types: comma-separated names of simeval.scenario_types.SCENARIO_TYPES."""
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    unknown = [n for n in names if n not in SCENARIO_TYPES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown scenario type {unknown[0] if unknown else text!r}; known: "
                                         f"{', '.join(SCENARIO_TYPES)}")
    return names


def _model_help(extra: str = "") -> str:
    return (f"predictor: {', '.join(predictor_names())}{extra}, a checkpoint folder, or an import path "
            "package.module:factory of your own predictor")


def _dataset_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("dataset (default: the embedded nuScenes-format dataset, generated on first use)")
    g.add_argument("--dataroot", metavar="DIR", help="nuScenes root folder holding v1.0-*/ and maps/ (with the v1.3 map expansion)")
    g.add_argument("--version", metavar="V", help="nuScenes version folder: v1.0-mini or v1.0-trainval (default: the one found in --dataroot)")


OFFICIAL_SETS = "$SIMEVAL_HOME/trajectory_sets/ (default ~/.cache/simeval/trajectory_sets/)"  # where official files are found
MODES_HELP = (f"trajectory-set size, i.e. epsilon 8, 4 or 2 m (default 64): the official nuScenes file epsilon_8.pkl, "
              f"epsilon_4.pkl or epsilon_2.pkl when it lies in {OFFICIAL_SETS}, else a greedy cover of the training futures")


def _trajectory_set_option(p, beside_checkpoint: bool = True) -> None:
    """--trajectory-set, on every command that loads or trains a CoverNet model."""
    p.add_argument("--trajectory-set", metavar="FILE.pkl",
                   help="the trajectory set of the model: a file in the official nuScenes format (epsilon_8.pkl, ...), "
                   "read with a restricted unpickler" + ("; beside --checkpoint it must be the checkpoint's own set"
                                                         if beside_checkpoint else ""))


def _decoder_options(p: argparse.ArgumentParser, training: bool = False) -> None:
    """--decoder and --mtp-modes, on every command that trains or loads a trained model."""
    where = ("" if training else " of the trained model's cached default checkpoint; beside --checkpoint it must be "
             "the checkpoint's own (without it the checkpoint's is used)")
    p.add_argument("--decoder", choices=DECODER_NAMES, help=f"decoder{where}: covernet (logits over the trajectory "
                   "set) or mtp (Multiple-Trajectory Prediction: --mtp-modes regressed trajectories and their "
                   "probabilities, trained with the nuScenes devkit's MTPLoss; no trajectory set) (default covernet)")
    p.add_argument("--mtp-modes", type=int, metavar="M", help="with --decoder mtp: the number of regressed trajectories "
                   f"(default {MTP_MODES}, the largest k of the metrics; the devkit's own MTP runs use 1)")


def _finetune_options(p: argparse.ArgumentParser, training: bool = False) -> None:
    """--finetune and the LoRA settings, on every command that trains or picks a trained model's default checkpoint."""
    where = "" if training else " of the trained model's cached default checkpoint (beside --checkpoint: must be the checkpoint's)"
    defaults = "; ".join(f"{kind} {','.join(names)}" for kind, names in LORA_TARGETS.items())
    g = p.add_argument_group("fine-tuning of the encoder" + where)
    g.add_argument("--finetune", choices=FINETUNE_MODES, help="how the pre-trained encoder trains: frozen (not "
                   "trained; its embeddings are computed once and cached), full (every weight trained), lora (its "
                   "weights frozen, low-rank LoRA adapters trained through peft; the encoder runs at every step); "
                   "the text encoders and BEiT take all three (other transformers models lora with --lora-targets "
                   "naming their linear layers), ResNet and efficientnet-lite0 frozen or full; not the joint models, whose parts are trained "
                   "(default: the profile's: default frozen text, partly frozen image; paper full). On the default "
                   "profile a text model's full and lora start from its frozen checkpoint (trained first) and train "
                   "one pass over the frozen model's 2,000 samples, ~7 minutes on 2 cores")
    g.add_argument("--lora-rank", type=int, metavar="R", help=f"with --finetune lora: the adapters' rank r (default {LORA_RANK})")
    g.add_argument("--lora-alpha", type=finite_float, metavar="A", help="with --finetune lora: the adapters' scale, the update "
                   f"is multiplied by A / R (default {LORA_ALPHA:g})")
    g.add_argument("--lora-targets", metavar="NAME,NAME", help="with --finetune lora: comma-separated names of the "
                   f"linear modules adapted (default: the attention query and value projections: {defaults})")


def _executor_options(p: argparse.ArgumentParser, what: str, default: str = DEFAULT_BACKEND) -> None:
    """--backend, --workers, --ray-address: where `what` runs (simeval.app.executors), by default on `default`."""
    g = p.add_argument_group("where the work runs")
    g.add_argument("--backend", default=default, choices=BACKENDS,
                   help=f"run {what} in this process (local), in --workers processes on this machine (processes) or in "
                   f"--workers Ray actors (ray); the same results for every backend (default {default})")
    g.add_argument("--workers", type=int, default=DEFAULT_WORKERS, metavar="N",
                   help=f"parallel workers, each with its share of the cores for torch (default {DEFAULT_WORKERS}: "
                   "the CPU cores, at most 4); processes start only once the work left outweighs their start, "
                   "a short run stays in this process")
    g.add_argument("--ray-address", metavar="ADDRESS",
                   help="with --backend ray: the cluster, auto (the one `ray start` runs here) or ray://HOST:PORT "
                   "(default: a local cluster started for the run); the dataroot and SIMEVAL_HOME must be the same "
                   "path on every node")


def _closed_loop_options(p: argparse.ArgumentParser) -> None:
    """The options `simeval highway` and `simeval replay` share."""
    p.add_argument("--checkpoint", metavar="PATH", help="trained checkpoint folder instead of the cached default")
    _trajectory_set_option(p)
    _decoder_options(p)
    _finetune_options(p)
    p.add_argument("--select", nargs="+", default=["argmax"], choices=SELECT_STRATEGIES, metavar="STRATEGY",
                   help="how the model's mode is chosen at each replanning step, one table row each: argmax (default), "
                   "hysteresis (keep the current mode unless another is more probable by --margin), expected "
                   "(probability-weighted mean of the --top-k modes), safe (the --top-k modes re-ranked by collision, "
                   "drivable area and TTC along their plans)")
    p.add_argument("--replan-hz", type=finite_float, default=DEFAULT_REPLAN_HZ, metavar="HZ",
                   help=f"replanning rate of the model; the plan is tracked at every 0.1 s step (default {DEFAULT_REPLAN_HZ:g}; "
                   "nuPlan's is 10; must divide 10)")
    p.add_argument("--margin", type=finite_float, default=0.1, metavar="P", help="hysteresis margin in probability (default 0.1)")
    p.add_argument("--top-k", type=int, default=5, metavar="K", help="modes averaged by expected / re-ranked by safe (default 5)")
    p.add_argument("--video", metavar="DIR", help="write one mp4 per episode into DIR")
    p.add_argument("--metric", action="append", default=[], metavar="PKG.MOD:FACTORY",
                   help="a metric of your own (repeatable): an import path of a simeval.metric.Metric or of a factory "
                   "returning one; a field of every episode row and a summary column, in the score if it has a role")
    _executor_options(p, "the episodes")
    p.add_argument("--envs-per-worker", type=int, default=1, metavar="N",
                   help="episodes each worker steps together, their replanning Scenes predicted in one batch, same "
                   "results as one at a time (default 1)")
    p.add_argument("--out", metavar="DIR", help="output folder for episodes.jsonl, run.json and the summary (default runs/<timestamp>)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out, skipping finished episodes")
    p.add_argument("--overwrite", action="store_true", help="replace the results an earlier run left in --out")
    p.add_argument("--retry-errors", action="store_true", help="with --resume: run again the episodes that recorded an error")
    _no_report_option(p)


def _no_report_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-report", action="store_true", help="do not write the report site into --out/report/ "
                   "(simeval report builds one later)")


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (with where to look), exit 2, like every other bad input."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="simeval",
        description="Evaluate trajectory predictors (image, text and joint CoverNet models, physics baselines) "
        "open loop on nuScenes and closed loop as driving policies in highway-env and nuScenes log replay.",
    )
    parser.add_argument("--debug", action="store_true", help="print the traceback of an unexpected error (it goes to a log file otherwise)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("nuscenes", help="open-loop nuScenes metrics (the paper's Table I) and the closed-loop replay table",
                       description="Predict every sample of a nuScenes prediction-challenge split and print minADE_k, minFDE_k and "
                       "MissRate_k (k = 1, 5, 10) in the layout of the paper's Table I, then the closed-loop nuScenes-replay table.")
    p.add_argument("--model", required=True, metavar="MODEL", help=_model_help(", or all (every row of --profile: "
                   "on default every registered predictor, on paper the 23 rows of the paper's Table I)"))
    p.add_argument("--profile", default="default", choices=PROFILE_NAMES, help="how trained models are trained when "
                   "missing: default (2-core CPU) or paper (the paper's encoders and heads, each Table I row at its "
                   "own set size; for a GPU)")
    p.add_argument("--checkpoint-dir", metavar="DIR", help="each trained row's checkpoint is DIR/<row> (e.g. "
                   "DIR/beit-b-415, DIR/text): loaded when finished there, else trained there first")
    p.add_argument("--compare-paper", action="store_true", help="print the paper's Table I figures under each row "
                   "it has (the physics baselines; every row of the paper profile)")
    p.add_argument("--no-baselines", action="store_true", help="with one --model: leave out the physics baselines' "
                   "rows (cv, oracle) printed above it")
    _dataset_options(p)
    p.add_argument("--split", choices=SPLITS, help="challenge split (default val; mini_val on v1.0-mini)")
    tset = p.add_mutually_exclusive_group()
    tset.add_argument("--modes", type=int, choices=MODE_CHOICES, help=MODES_HELP + "; beside --checkpoint it must be "
                      "the checkpoint's own set (without --modes a checkpoint uses its own)")
    _trajectory_set_option(tset)
    p.add_argument("--checkpoint", metavar="PATH", help="trained checkpoint folder to evaluate instead of the cached default")
    _decoder_options(p)
    _finetune_options(p)
    p.add_argument("--out", metavar="DIR", help="output folder for metrics.json, metrics.csv and the submission (default runs/<timestamp>)")
    p.add_argument("--limit", type=int, metavar="N", help="evaluate only the first N tokens of the split")
    # 128: a batch's ~85 distinct prompts make 12 even passes of MiniLM on 2 cores (32 made 3 of 8, 8, 5: one core
    # idled through the last), and 8 passes of IMAGE_FEATURE_BATCH rasters
    p.add_argument("--batch-size", type=int, default=128, metavar="B", help="prediction batch size (default 128)")
    p.add_argument("--device", default="cpu", help="torch device: cpu or cuda (default cpu)")
    p.add_argument("--offroad", action="store_true", help="also compute the devkit's OffRoadRate (slow: rasterizes whole maps)")
    p.add_argument("--open-loop-only", action="store_true", help="skip the closed-loop nuScenes-replay table")
    _executor_options(p, "the prediction (in batches of --batch-size tokens)", IN_PROCESS_BACKEND)
    p.add_argument("--overwrite", action="store_true", help="replace the results an earlier run left in --out")
    _no_report_option(p)

    p = sub.add_parser("highway", help="closed-loop episodes in highway-env, scored with nuPlan's closed-loop score",
                       description="Drive a predictor as a policy in highway-env beside baselines on the same seeds, and score "
                       "every episode with nuPlan's closed-loop score (collisions, drivable area, driving direction, progress "
                       "against highway-env's IDM driving the same seed, TTC, speed limit, comfort).")
    p.add_argument("--env", default="highway-fast-v0", choices=ENV_NAMES, help="highway-env environment (default highway-fast-v0)")
    p.add_argument("--model", default="joint", metavar="MODEL", help=_model_help(", idm") + "; driven as the policy (default joint)")
    p.add_argument("--baselines", nargs="*", default=["idm", "cv"], metavar="NAME",
                   help="baselines driven on the same seeds (default idm cv; lane-cv and lane-idm follow the lane "
                        "centreline through the same tracker as the model: the harness without a learned predictor)")
    p.add_argument("--episodes", type=int, default=50, metavar="N",
                   help=f"episodes per policy, at most {MAX_HIGHWAY_EPISODES:,} (default 50)")
    p.add_argument("--action", default="continuous", choices=ACTION_SPACES, help="action space the policy drives through (default continuous)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the first episode; episode i uses S + i (default 0)")
    _closed_loop_options(p)
    p.add_argument("--video-view", default=HIGHWAY_VIDEO_VIEWS[0], choices=HIGHWAY_VIDEO_VIEWS,
                   help="what --video shows: highway-env (default: highway-env's own drawing) or birdseye (the view "
                   "of simeval replay's videos: the ego's trail, the plan it tracks, the model's top modes with their "
                   "probabilities, collisions, the time and the running metrics)")

    p = sub.add_parser("replay", help="closed-loop nuScenes log replay, scored with nuPlan's closed-loop score",
                       description="Drive a predictor as a policy in nuScenes log replay (simeval/NuScenesReplay-v0) beside "
                       "baselines on the same episodes, and score every episode with nuPlan's closed-loop score against the "
                       "logged ego. Episodes: per scene of the split, the target vehicles (a prediction token whose agent "
                       f"drives at least {MOVING_M:g} m in its logged 6 s and has a velocity estimate) at {STARTS_PER_SCENE} "
                       f"start times ({START_SPACING_S:g} s apart from the second keyframe), at most {TARGETS_PER_START} "
                       "per start time, nearest to the data-collection car first; each lasts --horizon or the rest of its log. "
                       "The data-collection car (ego_pose) is an obstacle like any logged agent; collisions are recorded "
                       "and the episode goes on.")
    p.add_argument("--model", default="joint", metavar="MODEL", help=_model_help() + "; driven as the policy (default joint)")
    p.add_argument("--baselines", nargs="*", default=["log", "lane-idm", "cv"], metavar="NAME",
                   help="baselines driven on the same episodes (default log lane-idm cv; log follows the logged ego "
                        "through the same tracker: the expert, its distance to the log is the tracker's error; "
                        "log-exact places the ego on its logged poses at every step: the data's own ceiling)")
    _dataset_options(p)
    p.add_argument("--split", choices=SPLITS, help="challenge split (default val; mini_val on v1.0-mini)")
    p.add_argument("--agents", default="log", choices=AGENT_MODES,
                   help="the other road users: log (replay their log, nuPlan's CLS-NR) or idm (vehicles follow their logged "
                        "paths with IDM behind whatever is ahead, nuPlan's CLS-R) (default log)")
    p.add_argument("--episodes", type=int, metavar="N", help="run a seeded sample of N episodes of the set (default: all of them)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the --episodes and --per-type samples (default 0)")
    p.add_argument("--scenario-types", type=scenario_type_names, metavar="T1,T2",
                   help="keep the episodes of any of these scenario types (docs/scenario-types.md: rules computed from "
                   f"the log; {', '.join(SCENARIO_TYPES)})")
    p.add_argument("--per-type", type=int, metavar="N",
                   help="a seeded sample of N episodes of each scenario type (of --scenario-types, or of every type the "
                   "set has); an episode drawn for one type counts for each of its types")
    p.add_argument("--horizon", type=finite_float, default=EPISODE_S, metavar="SECONDS",
                   help=f"episode length, cut to the ego's remaining log (default {EPISODE_S:g})")
    p.add_argument("--ego-categories", nargs="+", default=list(DEFAULT_EGO_CATEGORIES), choices=EGO_CATEGORIES,
                   metavar="CATEGORY",
                   help="nuScenes categories the ego may have (default vehicle.car, as nuPlan's ego is a car; any of "
                        f"{', '.join(EGO_CATEGORIES)}); each row says its ego_category")
    p.add_argument("--tracker", default="simeval", choices=TRACKERS,
                   help="how plans are tracked: simeval (spline plan, lateral LQR on highway-env's centre-pivot "
                        "bicycle) or lqr (nuPlan's LQR tracker on nuPlan's rear-axle bicycle with its 0.2 s / 0.05 s "
                        "actuator lags, steering within pi/3; simeval/lqr.py) (default simeval)")
    _closed_loop_options(p)
    p.add_argument("--video-view", default=VIDEO_VIEWS[0], choices=VIDEO_VIEWS,
                   help="what --video shows: birdseye (default: the map around the ego, every road user's box, the "
                   "ego's trail, the plan it tracks, the model's top modes with their probabilities, collisions, the "
                   "time and the running metrics) or raster (the model's 500 px input raster)")

    p = sub.add_parser("train", help="train an image, text, text-discrete, joint, text-agents or joint-agents predictor",
                       description="Train a CoverNet-style predictor on a nuScenes(-format) training split (train; on "
                       "v1.0-mini mini_train less a held-out share of its scenes) and keep the epoch of least loss on the "
                       "selection split (train_val; on v1.0-mini that held-out share) as safetensors plus a JSON config; "
                       "`simeval nuscenes` reports on a third split (val, mini_val).")
    p.add_argument("--model", required=True, choices=TRAINABLE, help="model to train (text-agents, joint-agents: "
                   f"text, joint reading the Bézier prompt that lists the {AGENTS_PROMPT_NEIGHBOURS} nearest other agents)")
    _dataset_options(p)
    p.add_argument("--profile", default="default", choices=PROFILE_NAMES, help="default: sized for a 2-core CPU; paper: the paper's settings (GPU)")
    p.add_argument("--head", choices=HEAD_NAMES, help="head over the trajectory set; linear: the encoder's Hugging "
                   "Face classifier head, fed by the encoder alone; covernet: the nuScenes devkit's (agent state "
                   "concatenated, dense layers) (default: the profile's)")
    eps = p.add_mutually_exclusive_group()
    eps.add_argument("--modes", type=int, choices=MODE_CHOICES, help=MODES_HELP)
    eps.add_argument("--epsilon", type=float, choices=sorted(EPSILON_TO_MODES, reverse=True), help="greedy set-cover tolerance [m] for a set built from the training futures")
    _trajectory_set_option(eps, beside_checkpoint=False)
    _decoder_options(p, training=True)
    _finetune_options(p, training=True)
    p.add_argument("--image-encoder", metavar="NAME", help="image encoder: efficientnet-lite0, microsoft/resnet-50, microsoft/resnet-152, "
                   "microsoft/beit-base-patch16-224-pt22k-ft22k or a local folder (default from the profile)")
    p.add_argument("--text-encoder", metavar="NAME", help="BERT-style text encoder: all-MiniLM-L6-v2 (offline), distilbert-base-uncased "
                   "or a local folder (default from the profile)")
    p.add_argument("--max-train", type=int, metavar="N", help="train on a seeded subset of N training samples (default from the profile)")
    p.add_argument("--max-val", type=int, metavar="N", help="select the best epoch on a seeded subset of N samples of the selection split (default from the profile)")
    p.add_argument("--epochs", type=int, metavar="N", help="training epochs (default from the profile)")
    p.add_argument("--batch-size", type=int, metavar="B", help="batch size (default from the profile); under "
                   "accelerate launch the global batch, shared out among the processes")
    p.add_argument("--device", help="torch device: cpu, cuda or cuda:N (default cpu); under `accelerate launch` cpu "
                   "or cuda, each process on its own GPU (default: the launcher's, cuda unless it was given --cpu)")
    p.add_argument("--precision", default="fp32", choices=PRECISION_NAMES, help="bf16 or fp16: mixed precision "
                   "through accelerate's autocast (fp16 needs cuda; bf16 runs on CPU too) (default fp32)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--out", metavar="DIR", help="checkpoint folder (default: the user cache folder)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted training run in --out")
    _executor_options(p, "the frozen-feature extraction", IN_PROCESS_BACKEND)
    p.add_argument("--dry-run", action="store_true", help="build the model from the encoders' known configurations "
                   "(no weights, no data, no hub), the head sized for --modes (--mtp-modes with --decoder mtp), print its parameter counts (last line: "
                   "one JSON object) and stop")

    p = sub.add_parser("data", help="generate the embedded dataset, or print dataset and prompt statistics",
                       description="Work with nuScenes-format data.")
    dsub = p.add_subparsers(dest="data_command", metavar="ACTION")
    g = dsub.add_parser("generate", help="write a dataset in the genuine nuScenes format",
                        description="Simulate traffic (IDM + MOBIL) on a generated road network and write it as nuScenes tables, "
                        "map expansion and prediction splits, loadable by the unmodified nuscenes-devkit.")
    g.add_argument("--out", required=True, metavar="DIR", help="dataroot to write (an empty or new folder)")
    g.add_argument("--overwrite", action="store_true", help="write into a non-empty folder, replacing the files generated there")
    g.add_argument("--scenes", type=int, metavar="N", help="number of scenes (default: the embedded default's size)")
    g.add_argument("--version", default=GENERATED_VERSION, choices=GENERATED_VERSIONS,
                   help=f"{GENERATED_VERSION}: every scene in the tables; {MINI_VERSION}: the ten official mini scenes in "
                   "the tables and every scene in the split file, as in the real mini download "
                   f"(default {GENERATED_VERSION})")
    g.add_argument("--seed", type=int, default=0, metavar="S", help="random seed; the same seed writes byte-identical files (default 0)")
    _executor_options(g, "the simulation of the dataset's logs (one task per log: train and val)")
    s = dsub.add_parser("stats", help="scenes and samples per split, prompt token lengths, Bézier fit error",
                        description="Dataset statistics: scenes and samples per split, Bézier vs discretized prompt token lengths "
                        "(the paper's 352 vs 804 tokens), the Bézier prompt's also with its N nearest agents listed "
                        "(rows bezier+N-agents: what text-agents reads), Bézier fit error, speed distribution of the futures.")
    _dataset_options(s)
    s.add_argument("--split", choices=SPLITS, help="challenge split to analyse (default val; mini_val on v1.0-mini)")
    s.add_argument("--limit", type=int, metavar="N", help="analyse N tokens spread evenly over the split (default all)")
    s.add_argument("--json", action="store_true", help="print the statistics as one JSON object instead of tables")

    p = sub.add_parser("show", help="draw one sample: raster, ground truth, top-5 predictions and the prompt",
                       description="Write one picture of a sample: the raster with the ground-truth future and the top-5 predicted "
                       "trajectories (probabilities in the legend), and the prompt text beside it.")
    p.add_argument("--model", default="cv", metavar="MODEL", help=_model_help() + "; its trajectories are drawn (default cv)")
    _dataset_options(p)
    p.add_argument("--split", choices=SPLITS, help="challenge split (default val; mini_val on v1.0-mini)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--index", type=int, default=0, metavar="I", help="index of the sample in the split (default 0)")
    which.add_argument("--token", metavar="INSTANCE_SAMPLE", help="prediction token instance_sample")
    p.add_argument("--checkpoint", metavar="PATH", help="trained checkpoint folder")
    _trajectory_set_option(p)
    _decoder_options(p)
    _finetune_options(p)
    p.add_argument("--out", default="show.png", metavar="FILE.png", help="picture to write (default show.png)")
    p.add_argument("--device", default="cpu", help="torch device: cpu or cuda (default cpu)")

    p = sub.add_parser("compare", help="does the open-loop ranking predict the closed-loop one? rank correlations "
                       "with intervals", description="Match the predictors of an open-loop run (simeval nuscenes) and "
                       "closed-loop runs (simeval highway, simeval replay) by name and print, per open-loop metric and "
                       "environment, Kendall's tau-b and Spearman's rho of the metric with the closed-loop score, their "
                       "bootstrap 95 % intervals (resampling the open-loop samples and the episodes), a two-sided "
                       "permutation p-value, the sign in words and what the data support; compare.json and "
                       "compare.csv go into --out.")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders: at least one of simeval nuscenes (its "
                   "metrics.json and samples_*.csv) and one of simeval highway or replay (run.json, episodes.jsonl); "
                   "a predictor in several runs of one kind must have the same values there")
    p.add_argument("--rename", nargs=3, action="append", default=[], metavar=("RUN", "OLD", "NEW"),
                   help="in run RUN, or in every run given under the folder RUN, call predictor OLD NEW (repeatable): "
                   "tells apart variants that share a name, e.g. --rename runs/mtp text text-mtp for the runs "
                   "runs/mtp/open and runs/mtp/highway of a --decoder mtp model")
    p.add_argument("--exclude", action="append", default=[], metavar="NAME",
                   help="leave predictor NAME out of the comparison (repeatable), e.g. log, which drives the ground truth")
    p.add_argument("--metrics", nargs="+", metavar="METRIC", help="open-loop metrics to correlate, Table I's names "
                   "(default: every one in the runs: minADE_1/5/10, minFDE_1/5/10, MissRate_1/5/10)")
    p.add_argument("--bootstrap", type=int, default=BOOTSTRAP_RESAMPLES, metavar="N",
                   help=f"bootstrap resamples of the intervals (default {BOOTSTRAP_RESAMPLES})")
    p.add_argument("--permutations", type=int, default=PERMUTATIONS, metavar="N",
                   help=f"random pairings of the permutation test above {EXACT_MAX_PREDICTORS} predictors; up to "
                   f"{EXACT_MAX_PREDICTORS} every pairing is enumerated (default {PERMUTATIONS})")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the bootstrap and of the random pairings "
                   "(default 0; the same seed gives the same intervals)")
    p.add_argument("--out", metavar="DIR", help="output folder for compare.json and compare.csv (default runs/compare-<timestamp>)")
    p.add_argument("--overwrite", action="store_true", help="replace the results an earlier comparison left in --out")

    p = sub.add_parser("report", help="a static report site of run folders (opens from file://, no server)",
                       description="Build a static, self-contained site of run folders: an overview (settings, Table I "
                       "with the paper's figures, the closed-loop tables with intervals, simeval compare's rank "
                       "statistics), plots, a sortable and filterable episodes table, a page per episode and a failure "
                       "gallery. It opens from file:// without a server or network and can be moved or copied.")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders of simeval nuscenes, highway or replay")
    p.add_argument("--out", required=True, metavar="DIR", help="folder of the site (new, empty, or an earlier report, "
                   "which is rebuilt); open DIR/index.html")
    return parser


def _command(name: str):
    """The `run` of a subcommand, imported only when it runs (they pull in torch and the devkit; --help need not)."""
    if name == "nuscenes":
        from simeval.app.commands import nuscenes as command
    elif name == "highway":
        from simeval.app.commands import highway as command
    elif name == "replay":
        from simeval.app.commands import replay as command
    elif name == "train":
        from simeval.app.commands import train as command
    elif name == "data":
        from simeval.app.commands import data as command
    elif name == "compare":
        from simeval.app.commands import compare as command
    elif name == "report":
        from simeval.app.commands import report as command
    else:
        from simeval.app.commands import show as command
    return command.run


POSITIVE = ("limit", "batch_size", "episodes", "per_type", "workers", "envs_per_worker", "max_train", "max_val", "epochs",
            "scenes", "top_k", "mtp_modes", "bootstrap", "permutations")


def validate(args: argparse.Namespace) -> None:
    """Checks of the options that do not need the data, before any work (UserError -> one line, exit 2)."""
    for name in POSITIVE:
        value = getattr(args, name, None)
        if value is not None and value < 1:
            raise UserError(f"--{name.replace('_', '-')} {value}: must be at least 1")
    if args.command == "highway" and args.episodes > MAX_HIGHWAY_EPISODES:
        raise UserError(f"--episodes {args.episodes}: at most {MAX_HIGHWAY_EPISODES:,} per policy (split a larger "
                        "study into runs with different --seed)")
    if getattr(args, "mtp_modes", None) is not None and args.decoder != "mtp":
        raise UserError(f"--mtp-modes {args.mtp_modes}: needs --decoder mtp")
    if getattr(args, "decoder", None) == "mtp" and (getattr(args, "modes", None) or getattr(args, "trajectory_set", None)
                                                    or getattr(args, "epsilon", None)):
        raise UserError("--decoder mtp regresses its trajectories and has no trajectory set: leave out --modes, "
                        "--epsilon and --trajectory-set (its number of modes is --mtp-modes)")
    check_finetune_options(args)
    model = getattr(args, "model", None)
    if model in predictor_names():  # a registered rule-based predictor (cv, lane-idm, ...): before its data is made
        from simeval.app.zoo import check_trained_options

        check_trained_options(model, {name: getattr(args, name) for name in ("decoder", "mtp_modes", "finetune")
                                      if getattr(args, name, None) is not None})
    if getattr(args, "seed", None) is not None and args.seed < 0:
        raise UserError(f"--seed {args.seed}: must be 0 or more (environment and dataset seeds are non-negative)")
    address = getattr(args, "ray_address", None)
    if address is not None:
        check_ray_address(address, args.backend)
    device = getattr(args, "device", None)
    if device is not None:
        check_device(device)
    if getattr(args, "precision", None) is not None:  # simeval train: the device and precision it can run
        from predictors.train import resolve_device

        resolve_device(device, args.precision)
    check_encoder_options(args)


def check_encoder_options(args: argparse.Namespace) -> None:
    """simeval train's --image-encoder / --text-encoder: a folder that exists with a model in it, or a name whose
    weights are local or downloadable (a dry run needs no weights); UserError naming the option otherwise."""
    from predictors.encoders import LITE0, check_weights_available, resolve_pretrained

    for option in ("image_encoder", "text_encoder"):
        name = getattr(args, option, None)
        if name is None or name == LITE0:
            continue
        try:
            resolve_pretrained(name) if getattr(args, "dry_run", False) else check_weights_available(name)
        except UserError as exc:
            raise UserError(f"--{option.replace('_', '-')} {name}: {exc}") from exc


def check_finetune_options(args: argparse.Namespace) -> None:
    """UserError for LoRA settings given without --finetune lora or out of range."""
    given = [f"--{name.replace('_', '-')}" for name in ("lora_rank", "lora_alpha", "lora_targets")
             if getattr(args, name, None) is not None]
    if given and getattr(args, "finetune", None) != "lora":
        raise UserError(f"{', '.join(given)}: need --finetune lora")
    if getattr(args, "lora_rank", None) is not None and args.lora_rank < 1:
        raise UserError(f"--lora-rank {args.lora_rank}: must be at least 1")
    if getattr(args, "lora_alpha", None) is not None and not args.lora_alpha > 0:
        raise UserError(f"--lora-alpha {args.lora_alpha:g}: must be positive")
    targets = getattr(args, "lora_targets", None)
    if targets is not None and not all(t.strip() for t in targets.split(",")):
        raise UserError(f"--lora-targets {targets!r}: expected comma-separated module names, e.g. query,value")


def check_ray_address(address: str, backend: str) -> None:
    """UserError unless `address` is auto, ray://HOST:PORT or HOST:PORT, given with --backend ray."""
    if backend != "ray":
        raise UserError(f"--ray-address is for --backend ray (got --backend {backend})")
    host, _, port = address.split("://", 1)[-1].rpartition(":")
    scheme = address.split("://", 1)[0] if "://" in address else "ray"
    if address != "auto" and (scheme != "ray" or not host or not port.isdigit()):
        raise UserError(f"--ray-address {address}: expected auto or ray://HOST:PORT")


def check_device(device: str) -> None:
    """UserError unless `device` is cpu, or cuda[:N] with that CUDA device present."""
    kind, _, index = device.partition(":")
    if kind == "cpu" and not index:
        return
    if kind != "cuda" or (index and not index.isdigit()):
        raise UserError(f"--device {device}: expected cpu, cuda or cuda:N")
    import torch

    if not torch.cuda.is_available():
        raise UserError(f"--device {device}: no CUDA device is available here (use --device cpu)")
    if index and int(index) >= torch.cuda.device_count():
        raise UserError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def _log_traceback(command: str) -> Path | None:
    """Write the current exception's traceback to a log file under the cache folder (a temp folder if that fails)."""
    text = traceback.format_exc()
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    for folder in (lambda: cache_dir() / "logs", lambda: Path(tempfile.gettempdir()) / "simeval-logs"):
        try:
            path = folder() / f"{command}-{stamp}-{os.getpid()}.log"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            return path
        except OSError:
            continue
    return None


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        validate(args)
        return int(_command(args.command)(args) or 0)
    except UserError as exc:
        print(f"simeval {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"simeval {args.command}: interrupted; {interrupt_note(hasattr(args, 'resume'))}", file=sys.stderr)
        return INTERRUPTED_EXIT
    except Exception as exc:  # noqa: BLE001 -- a traceback on the terminal is never the interface
        if args.debug:
            raise
        log = _log_traceback(args.command)
        where = f"the traceback is in {log}" if log else "no log could be written"
        print(f"simeval {args.command}: unexpected error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
              f" ({where}; --debug prints it)", file=sys.stderr)
        return 1
    finally:
        release_out_folders()


def main(argv: list[str] | None = None) -> int:
    """The `simeval` command: SIGINT and SIGTERM end it as Ctrl-C does (workers stopped, exit 130)."""
    with interrupts_raised():
        try:
            return _main(argv)
        except KeyboardInterrupt:  # while the arguments were read, before the command began
            print("simeval: interrupted", file=sys.stderr)
            return INTERRUPTED_EXIT


if __name__ == "__main__":
    sys.exit(main())
