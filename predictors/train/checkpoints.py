"""Checkpoint folders of training: the default folder's name (model kind, profile, the settings that shape the
model, the decoder's outputs, the data), the record of a started run that a resume must match, and the trained
checkpoints a run starts from (a joint model's parts, a FinetuneStage's frozen-encoder model).

A default folder is `cache_dir()/checkpoints/<kind>-<profile><settings hash>-<outputs>-<data>[-<overrides hash>]`;
its settings hash covers the profile settings that shape the kind and the code that makes its inputs (its input
object's `code_modules`, predictors.inputs), so changing either never reuses an old checkpoint and changing another
kind's settings does not retrain this one.
"""
from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from predictors.cache import code_digest
from predictors.encoders import ImageEncoderConfig, LoraSettings, TextEncoderConfig, finetune_mode
from predictors.inputs import INPUTS, PROMPTS
from predictors.models import CoverNetModel, ModelConfig, damaged, load_model
from predictors.train.profiles import Profile, TrainConfig, get_profile
from predictors.trajectory_sets import TrajectorySet
from simeval.errors import UserError
from simeval.source import SceneSource
from simeval.storage import file_sha256_hex, sha256_hex, write_json_atomic


def write_json(path: Path, obj: Any) -> None:
    write_json_atomic(path, obj, indent=2, sort_keys=True, default=str)


def default_folder(kind: str, profile: str, tset_sha: str, fingerprint: str, overrides: dict[str, Any] | None = None) -> Path:
    """cache_dir()/checkpoints/<model>-<profile><settings hash>-<set hash>-<data fingerprint>[-<overrides hash>].

    `tset_sha` is `DecoderModes.key`: the set's hash for the covernet decoder, mtp<M> for mtp, so the two coexist.

    The settings hash covers the profile settings that shape this model (`_settings_digest`), so changing them
    never reuses an old checkpoint, and changing another model's settings does not retrain this one.
    """
    from simeval.paths import cache_dir

    settings = _settings_digest(kind, get_profile(profile))
    name = f"{kind}-{profile}{settings}-{tset_sha}-{sha256_hex(str(fingerprint), length=12)}"
    if overrides:
        name += "-" + sha256_hex(json.dumps(overrides, sort_keys=True), length=8)
    return cache_dir() / "checkpoints" / name


def _settings_digest(kind: str, profile: Profile) -> str:
    """Hash of the profile settings that shape a `kind` model (joint: its parts' too), 6 hex digits."""
    inputs = INPUTS[kind]  # a *-agents kind trains like the kind it extends; its name keeps its folders apart
    # a covernet head hashes as before heads had kinds, so the checkpoints trained then keep their folders
    head = {k: v for k, v in asdict(profile.head).items() if (k, v) != ("kind", "covernet")}
    relevant = {"head": head, "train": {p: asdict(profile.train[p]) for p in inputs.profile_kinds if p in profile.train}}
    if inputs.reads_image:
        relevant["image"] = _encoder_settings(profile.image)
    if inputs.reads_text:
        relevant["text"] = _encoder_settings(profile.text)
    if inputs.blends:
        relevant["blend_dim"] = profile.blend_dim
    neighbours = PROMPTS[inputs.prompt].neighbours if inputs.prompt is not None else None
    if neighbours is not None:
        relevant["neighbours"] = neighbours
    # the code that turns Scenes into the model's inputs: a changed prompt or raster must not reuse a model
    # trained on the old one
    relevant["inputs"] = [code_digest(m) for m in inputs.code_modules]
    return sha256_hex(json.dumps(relevant, sort_keys=True, default=str), length=6)


def _encoder_settings(encoder: ImageEncoderConfig | TextEncoderConfig) -> dict[str, Any]:
    """An encoder config as its settings hash sees it: without LoRA (and a text encoder's own dropout) it hashes as
    before those settings were, so the checkpoints trained then keep their folders."""
    out = asdict(encoder)
    for name in ("lora", "dropout"):
        if name in out and out[name] is None:
            del out[name]
    return out


def is_finished(folder: Path) -> bool:
    """True when `folder` holds a finished training run (its best checkpoint and a finished train_state.json)."""
    state = folder / "train_state.json"
    return (folder / "config.json").is_file() and state.is_file() and json.loads(state.read_text()).get("finished", False)


def data_fingerprint(train_source: SceneSource, selection_source: SceneSource) -> str:
    """The identity of the data a checkpoint is made from: its training and its selection split."""
    return sha256_hex(train_source.fingerprint, selection_source.fingerprint, length=16)


def check_same_run(folder: Path, cfg: ModelConfig, tcfg: TrainConfig) -> None:
    """A run found in `folder` must have been started with the same model, set, prompt and encoders."""
    path = folder / "train_request.json"
    if not path.is_file():
        return
    old = json.loads(path.read_text())
    prev = ModelConfig.from_json(old["model"])
    checks = [("model", prev.model, cfg.model), ("trajectory set", prev.trajectory_set_sha, cfg.trajectory_set_sha),
              ("prompt type", prev.prompt, cfg.prompt),
              ("image encoder", prev.image and prev.image.model, cfg.image and cfg.image.model),
              ("text encoder", prev.text and prev.text.model, cfg.text and cfg.text.model),
              ("head", prev.head.kind, cfg.head.kind), ("decoder", prev.decoder, cfg.decoder),
              ("image fine-tuning", prev.image and prev.image.lora, cfg.image and cfg.image.lora),
              ("text fine-tuning", prev.text and (finetune_mode(prev.text), prev.text.lora),
               cfg.text and (finetune_mode(cfg.text), cfg.text.lora)),
              ("number of modes", prev.num_modes, cfg.num_modes),
              ("data", prev.data_fingerprint, cfg.data_fingerprint), ("profile", prev.profile, cfg.profile)]
    for what, a, b in checks:
        if a != b:
            raise UserError(f"{folder}: the run there was started for {what} {a!r}, not {b!r}; choose another --out")
    if old.get("train") != asdict(tcfg):
        raise UserError(f"{folder}: the run there used training settings {old.get('train')}, not {asdict(tcfg)}; "
                        "resume with the same settings or choose another --out")


def on_trained_parts(cfg: ModelConfig, tset: TrajectorySet | None,
                     parts: dict[str, Path]) -> tuple[CoverNetModel, ModelConfig]:
    """A joint kind's model built on its trained image and text parts (checkpoint folders, the same decoder and
    modes), whose encoders it freezes (predictors.inputs.JointInput)."""
    same = {"trajectory_set": tset} if tset is not None else {"mtp_modes": cfg.num_modes}
    part_models = {part: load_model(parts[part], device="cpu", model=kind, decoder=cfg.decoder, **same)[0]
                   for part, kind in INPUTS[cfg.model].parts.items()}
    cfg = replace(cfg, image=part_models["image"].config.image, text=part_models["text"].config.text,
                  parts={p: f"{Path(f).name}@{weights_digest(f)}" for p, f in parts.items()})
    model = CoverNetModel(cfg, tset.trajectories if tset is not None else None)
    model.image.load_state_dict(part_models["image"].image.state_dict())
    model.text.load_state_dict(part_models["text"].text.state_dict())
    return model, cfg


def load_stage_start(model: CoverNetModel, folder: Path) -> None:
    """Load a FinetuneStage's starting checkpoint into `model`: every weight but the encoders' (the pre-trained ones
    they both start from; LoRA's adapters start at zero, so `model` then computes what that checkpoint does)."""
    start, _ = load_model(folder, device="cpu", model=model.config.model, decoder=model.config.decoder)
    weights = {k: v for k, v in start.state_dict().items() if not k.startswith(("text.", "image."))}
    missing, unexpected = model.load_state_dict(weights, strict=False)
    stray = [k for k in missing if not k.startswith(("text.", "image."))] + list(unexpected)
    if stray:
        raise damaged(folder, f"its weights do not fit this model ({', '.join(stray[:3])})")


def weights_digest(folder: Path) -> str:
    """sha256 of a checkpoint's weights: how a config names the checkpoints it was made from (`parts`)."""
    return file_sha256_hex(Path(folder) / "model.safetensors")


def folder_overrides(profile: Profile, seed: int = 0, image_model: str | None = None, text_model: str | None = None,
                     head: str | None = None, precision: str = "fp32", finetune: str | None = None,
                     lora: LoraSettings | None = None, **settings: Any) -> dict[str, Any]:
    """The settings that differ from the profile's defaults: they become part of the default folder's name.

    Mixed precision trains another model, the number of processes does not (the same global batches). A
    --finetune mode is named whenever it is given (the profile's mode differs between image and text models),
    LoRA with its rank, alpha and targets as given."""
    out = {k: v for k, v in settings.items() if v is not None}
    if finetune is not None:
        out["finetune"] = finetune
        if finetune in profile.finetune:  # its stage's settings (used where the kind's encoder is frozen)
            out["finetune_stage"] = asdict(profile.finetune[finetune])
    if lora is not None:
        out["lora"] = asdict(lora)
    if precision != "fp32":
        out["precision"] = precision
    if seed:
        out["seed"] = seed
    if image_model and image_model != profile.image.model:
        out["image_model"] = image_model
    if text_model and text_model != profile.text.model:
        out["text_model"] = text_model
    if head and head != profile.head.kind:
        out["head"] = head
    return out
