"""`simeval train`: train a CoverNet predictor of a kind of predictors.kinds.KINDS and keep the best checkpoint.

The splits come with the dataroot's version (scenarios.nuscenes.VersionSplits): trained on train and selected on
train_val, or on v1.0-mini trained on mini_train less a held-out share of its scenes and selected on that share;
`simeval nuscenes` reports on the third split (val, mini_val). `--dry-run` builds the model without weights or
data and prints its parameter counts instead.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from predictors.covernet import HeadConfig
from predictors.models import decoder_of, trajectory_set_label
from predictors.train import is_main_process
from simeval.app.executors import executor_from_args
from simeval.app.outputs import hold_writer_lock, writable_folder
from simeval.app.request import ModelRequest
from simeval.app.zoo import train_model
from simeval.errors import UserError


def run(args: argparse.Namespace) -> int:
    if args.dry_run:
        return _dry_run(args)
    if args.version and not args.dataroot:
        raise UserError("--version needs --dataroot (the embedded dataset has a single version)")
    if args.resume and not args.out:
        raise UserError("--resume needs --out: the folder of the interrupted run")
    if args.out:
        created = not Path(args.out).exists()
        writable_folder(Path(args.out), "--out")
        if is_main_process():  # the rank that writes (under accelerate launch every rank runs this)
            hold_writer_lock(Path(args.out), created=created)
    with executor_from_args(args) as executor:  # runs the frozen-feature extraction; training stays here
        folder = train_model(args.model, dataroot=args.dataroot, version=args.version, profile=args.profile,
                             epsilon=args.epsilon, epochs=args.epochs, batch_size=args.batch_size, out=args.out,
                             resume=args.resume, seed=args.seed, image_model=args.image_encoder,
                             text_model=args.text_encoder, max_train=args.max_train, max_val=args.max_val,
                             head=args.head, precision=args.precision, map_chunks=executor.map_or_raise,
                             **ModelRequest.from_args(args).training_options())
    if not is_main_process():  # under accelerate launch the main process reports
        return 0
    cfg = json.loads((Path(folder) / "config.json").read_text())
    tr = cfg.get("training", {})
    rows = [("model", cfg["model"]), ("profile", cfg["profile"]),
            ("trajectory set", f"{trajectory_set_label(cfg)}, {cfg['num_modes']} modes, hash {cfg['trajectory_set_sha']}"),
            ("image encoder", (cfg.get("image") or {}).get("model", "-")),
            ("text encoder", (cfg.get("text") or {}).get("model", "-")),
            ("prompt", (cfg.get("text") or {}).get("prompt", "-")),
            ("head", HeadConfig(**cfg.get("head", {})).kind),  # checkpoints before heads had kinds: covernet
            ("decoder", f"{decoder_of(cfg)}, {cfg['num_modes']} modes"),
            ("fine-tuning", _finetune_label(cfg)),
            ("splits (train / selection)", f"{cfg['data']['train_split']} / {cfg['data']['selection_split']}"),
            ("samples (train / selection)", f"{cfg['data']['train_samples']} / {cfg['data']['val_samples']}"),
            ("processes / precision", f"{cfg.get('world_size', 1)} / {cfg.get('precision', 'fp32')}"),
            (f"best {cfg['data']['selection_split']} loss", f"{_loss_text(tr.get('best_val_loss'))} (epoch {tr.get('best_epoch')} of {tr.get('epochs')})"),
            ("time", f"{tr.get('total_seconds', tr.get('train_seconds', 0.0)):.0f} s"),
            ("checkpoint", str(folder))]
    _print_table(rows)
    return 0


def _loss_text(loss: float | None) -> str:
    """A loss of the training record: None where it was not finite (strict JSON holds no NaN)."""
    return "nan" if loss is None else f"{loss:.4f}"


def _dry_run(args: argparse.Namespace) -> int:
    """The model's settings and parameter counts as a table, then as one JSON object on the last line."""
    from predictors.train import architecture, decoder_modes
    from predictors.trajectory_sets import EPSILON_TO_MODES, load_official, resolve_epsilon

    if args.decoder == "mtp":  # M regressed trajectories, no set (decoder_modes checks the options, reads no data)
        modes = decoder_modes(None, args.decoder, args.mtp_modes, args.modes, args.epsilon, args.trajectory_set).num_modes
    elif args.trajectory_set:
        modes = len(load_official(args.trajectory_set))
    else:  # the size of the set --modes / --epsilon name (default 64), without building it
        modes = EPSILON_TO_MODES[resolve_epsilon(args.modes, args.epsilon)]
    request = ModelRequest.from_args(args)
    arch = architecture(args.model, modes, profile=args.profile, head=args.head, image_model=args.image_encoder,
                        text_model=args.text_encoder, decoder=args.decoder or "covernet", finetune=request.finetune,
                        lora=request.lora)
    parts = ", ".join(f"{name} {n:,}" for name, n in arch["parts"].items())
    _print_table([("model", f"{arch['model']} ({arch['profile']} profile)"), ("head", arch["head"]),
                  ("decoder", arch["decoder"]),
                  ("trajectory set" if arch["decoder"] == "covernet" else "regressed trajectories", f"{arch['num_modes']} modes"), ("image encoder", arch["image_encoder"] or "-"),
                  ("text encoder", arch["text_encoder"] or "-"),
                  ("fine-tuning", _lora_label(arch["finetune"], arch["lora"])),
                  ("parameters", f"{arch['parameters']:,} ({arch['parameters'] / 1e6:.1f} M: {parts})"),
                  ("trainable", f"{arch['trainable']:,} ({arch['trainable'] / 1e6:.1f} M)")])
    print(json.dumps(arch, sort_keys=True))
    return 0


def _finetune_label(cfg: dict) -> str:
    """How a checkpoint's encoder trained, from its config.json (joint: on its parts' frozen encoders)."""
    from predictors.models import checkpoint_finetune

    mode, lora, joint = checkpoint_finetune(cfg)
    if joint:
        return "frozen (its trained parts' encoders)"
    return _lora_label(mode, asdict(lora) if lora is not None else None)


def _lora_label(mode: str, lora: dict | None) -> str:
    if not lora:
        return mode
    return f"lora (rank {lora['rank']}, alpha {lora['alpha']:g}, targets {','.join(lora['targets'])})"


def _print_table(rows: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
