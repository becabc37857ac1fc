"""`train(...)`: one model trained from its settings, composed of the package's parts (profiles, feature collection,
the loop, distributed, checkpoint folders).

`train(kind, train_source, selection_source, **options)` takes the keywords of `TrainingSettings`; it fits one model on
a training split, computes the loss on a selection split after every epoch and keeps the best model by that
validation loss (as the paper does) as a checkpoint folder (predictors.models). The selection split is never the
reported one (scenarios.nuscenes.VersionSplits: train / train_val / val on v1.0-trainval).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

from predictors.encoders import LoraSettings
from predictors.inputs import INPUTS, ModelInput
from predictors.kinds import KINDS
from predictors.models import CoverNetModel, ModelConfig, read_config
from predictors.train.checkpoints import (check_same_run, data_fingerprint, default_folder, folder_overrides,
                                          load_stage_start, on_trained_parts, weights_digest, write_json)
from predictors.train.distributed import (accelerator_for, barrier, first_on_local_main, is_main_process,
                                          launched_world_size, resolve_device)
from predictors.train.features import MapChunks, Samples, collect, future_speed_range_mps, subset
from predictors.train.loop import fit
from predictors.train.profiles import (DecoderModes, FinetuneStage, Profile, TrainConfig, decoder_modes,
                                       finetune_stage, get_profile, head_of, model_config)
from simeval.errors import UserError
from simeval.source import SceneSource


@dataclass(frozen=True)
class TrainingSettings:
    """The options of one training run but its model kind and sources: the keywords of `train`.

    The trajectory set is `predictors.trajectory_sets.select_trajectory_set`: an official nuScenes pickle given as
    `trajectory_set` (read with the restricted unpickler); for `modes` (default 64) the official file in the cache
    folder when it is there; else the greedy cover of the training futures for `modes` / `epsilon`. `decoder` "mtp"
    (predictors.decoders) trains `mtp_modes` regressed trajectories instead, with no set (`decoder_modes`).
    `finetune` ("frozen", "full", "lora": predictors.kinds.FINETUNE_MODES) trains the encoder so instead of as the
    profile has it; "lora" with `lora`'s rank, alpha and targets (default LoraSettings()). Where the profile keeps
    the encoder frozen and has a FinetuneStage for the mode, training follows the stage's TrainConfig and starts
    from the kind's frozen default checkpoint (trained first, into the cache, when missing), recorded in the
    config's `parts["start"]`.
    """

    profile: str = "default"  # predictors.train.profiles.PROFILES
    # what the decoder predicts over (decoder_modes)
    modes: int | None = None  # the trajectory set's size (covernet decoder)
    epsilon: float | None = None  # [m] the set's cover tolerance
    trajectory_set: str | Path | None = None  # an official trajectory-set file
    decoder: str | None = None  # predictors.decoders.DECODERS; None: covernet
    mtp_modes: int | None = None  # the mtp decoder's regressed trajectories (None: MTP_MODES)
    # the model (model_config)
    head: str | None = None  # "linear" or "covernet" (predictors.covernet.HEADS) replaces the profile's kind of head
    image_model: str | None = None  # replaces the profile's image encoder
    text_model: str | None = None  # replaces the profile's text encoder
    finetune: str | None = None  # see above
    lora: LoraSettings | None = None  # finetune "lora": the adapters' rank, alpha and targets
    # the profile's TrainConfig, where given
    epochs: int | None = None
    batch_size: int | None = None
    max_train: int | None = None
    max_val: int | None = None
    seed: int = 0  # the subsets, the initial weights, the batches
    # where and how it runs
    device: str | None = None  # `resolve_device`'s, with `precision` ("fp32", "bf16", "fp16")
    precision: str = "fp32"
    out: str | Path | None = None  # the checkpoint folder (None: `default_folder` in the cache)
    resume: bool = False  # continue the interrupted run in `out`
    parts: dict[str, Path] | None = None  # a joint kind: the checkpoint folders of its trained image and text models
    progress: bool = True  # progress bars and lines (the main process only)
    map_chunks: MapChunks | None = None  # runs the frozen-feature extraction (`collect`); None: in this process

    def stage_start(self, device: str, progress: bool) -> "TrainingSettings":
        """The settings of the frozen-encoder run a FinetuneStage starts from: the same outputs, encoders, seed and
        precision, the profile's own optimisation and fine-tuning, in the default folder."""
        return replace(self, finetune=None, lora=None, epochs=None, batch_size=None, max_train=None, max_val=None,
                       out=None, resume=False, parts=None, device=device, progress=progress)


def train(model: str, train_source: SceneSource, selection_source: SceneSource, **options: Any) -> Path:
    """Train a `model` kind on `train_source`, keep the epoch of least loss on `selection_source`; returns the
    checkpoint folder (that epoch). `options` are the fields of `TrainingSettings`.

    The sources are any `simeval.source.SceneSource` (tokens, scene(token), fingerprint), with disjoint scenes;
    the split results are reported on must be a third one. A joint kind needs `parts`: the checkpoint folders of its
    trained image and text models (same data, set and profile), whose encoders it freezes. Under `accelerate launch`
    every process calls this and they train one model data-parallel (predictors.train.distributed), which its
    config.json records as `world_size`.
    """
    return train_with(model, train_source, selection_source, TrainingSettings(**options))


@dataclass(frozen=True)
class _Run:
    """What one training run resolved its settings to."""

    kind: str
    inputs: ModelInput
    settings: TrainingSettings
    profile: Profile
    stage: FinetuneStage | None  # the FinetuneStage it is, if any
    train: TrainConfig
    overrides: dict[str, Any]  # the TrainConfig settings given otherwise than the profile's
    device: str
    accelerator: Any | None  # predictors.train.distributed.accelerator_for
    world: int  # processes
    main: bool  # this process writes and prints
    progress: bool


def train_with(kind: str, train_source: SceneSource, selection_source: SceneSource,
               settings: TrainingSettings) -> Path:
    """`train` with its options as `TrainingSettings`."""
    run = _resolve(kind, settings)
    with first_on_local_main(run.accelerator):  # a greedy cover is built once and cached
        outputs = decoder_modes(train_source, settings.decoder, settings.mtp_modes, settings.modes, settings.epsilon,
                                settings.trajectory_set)
    tset = outputs.trajectory_set
    fingerprint = data_fingerprint(train_source, selection_source)
    cfg = model_config(kind, run.profile, head_of(run.profile, settings.head), outputs.num_modes,
                       tset.sha if tset is not None else "", tset.epsilon_m if tset is not None else None,
                       fingerprint, settings.image_model, settings.text_model, outputs.decoder, settings.finetune,
                       settings.lora)
    folder, resume, finished = _folder(run, cfg, outputs, fingerprint)
    if finished:
        return folder
    barrier(run.accelerator)  # every process has read the folder's state before the main one writes there

    t_start = time.perf_counter()
    mdl, cfg = _model(run, cfg, outputs, train_source, selection_source)
    mdl.to(run.device)
    tr_tokens = subset(train_source.tokens, run.train.max_train, settings.seed)
    va_tokens = subset(selection_source.tokens, run.train.max_val, settings.seed)
    if run.progress:
        what = f"{len(tset)} trajectories ({tset.source})" if tset is not None else f"mtp decoder, {outputs.num_modes} modes"
        print(f"simeval train: {kind} ({settings.profile} profile) on {len(tr_tokens)} of {len(train_source.tokens)} "
              f"training samples ({train_source.split}), {len(va_tokens)} selection samples ({selection_source.split}), "
              f"{what} -> {folder}", flush=True)
    if run.main:
        write_json(folder / "train_request.json", {"model": cfg.to_json(), "train": asdict(run.train), "seed": settings.seed})
    t0 = time.perf_counter()
    # every process needs all features (its share of each epoch's batches changes); the local main one computes
    # them first, the others then read them from the feature cache (and compute only what is not cacheable)
    with first_on_local_main(run.accelerator):
        tr = collect(mdl, train_source, tr_tokens, f"{kind}: features of the training samples", run.progress,
                     map_chunks=settings.map_chunks)
        va = collect(mdl, selection_source, va_tokens, f"{kind}: features of the selection samples", run.progress,
                     map_chunks=settings.map_chunks)
    feature_seconds = time.perf_counter() - t0
    extra = _record(run, tr, va, train_source, selection_source, tset)
    record = fit(mdl, tr, va, run.train, folder, seed=settings.seed, resume=resume, extra=extra, progress=run.progress,
                 device=run.device, accelerator=run.accelerator, selection_split=selection_source.split)
    total = time.perf_counter() - t_start
    if run.main:
        cfg_json = read_config(folder)
        cfg_json["training"].update({"feature_seconds": feature_seconds, "total_seconds": total})
        write_json(folder / "config.json", cfg_json)
    barrier(run.accelerator)  # the checkpoint is complete for every process (joint loads its parts next)
    if run.progress:
        print(f"simeval train: {kind} done in {total:.0f} s (features {feature_seconds:.0f} s); best "
              f"{selection_source.split} loss {record['best_val_loss']:.4f} at epoch {record['best_epoch']}; checkpoint {folder}", flush=True)
    return folder


def _resolve(kind: str, settings: TrainingSettings) -> _Run:
    """The profile, training settings, device and processes of a run; UserError for settings no run can take."""
    if kind not in KINDS:
        raise UserError(f"cannot train {kind!r}; trainable models: {', '.join(KINDS)}")
    inputs = INPUTS[kind]
    prof = get_profile(settings.profile)
    head_of(prof, settings.head)  # an unknown head fails before the device is looked at
    device = resolve_device(settings.device, settings.precision)
    stage = finetune_stage(kind, prof, settings.finetune)
    tcfg = stage.train if stage is not None else prof.train[inputs.train_as]
    # settings given as they are anyway do not key another folder (--max-train 2000 on the default profile)
    given = dict(epochs=settings.epochs, batch_size=settings.batch_size, max_train=settings.max_train,
                 max_val=settings.max_val)
    overrides = {k: v for k, v in given.items() if v is not None and v != getattr(tcfg, k)}
    tcfg = replace(tcfg, **overrides)
    if tcfg.epochs < 1 or tcfg.batch_size < 1:
        raise UserError(f"--epochs and --batch-size must be positive, got {tcfg.epochs} and {tcfg.batch_size}")
    if inputs.parts and not settings.parts:
        raise UserError(f"training {kind} needs the checkpoint folders of its trained image and "
                        f"{inputs.parts['text']} parts")
    accelerator = accelerator_for(device, settings.precision)
    if accelerator is not None and device == "cuda":
        device = str(accelerator.device)  # cuda:<local rank>
    main = is_main_process()
    torch.manual_seed(settings.seed)
    return _Run(kind, inputs, settings, prof, stage, tcfg, overrides, device, accelerator, launched_world_size(), main,
                settings.progress and main)


def _folder(run: _Run, cfg: ModelConfig, outputs: DecoderModes, fingerprint: str) -> tuple[Path, bool, bool]:
    """(the checkpoint folder, whether the run resumes there, whether a finished run is there already); UserError
    for a folder that holds another run, or none to resume."""
    s = run.settings
    key = folder_overrides(run.profile, seed=s.seed, image_model=s.image_model, text_model=s.text_model, head=s.head,
                           precision=s.precision, finetune=s.finetune, lora=s.lora, **run.overrides)
    folder = Path(s.out) if s.out is not None else default_folder(run.kind, s.profile, outputs.key, fingerprint, key)
    folder.mkdir(parents=True, exist_ok=True)
    resume = s.resume
    if (folder / "train_state.json").is_file():
        state = json.loads((folder / "train_state.json").read_text())
        if state.get("finished") and (folder / "config.json").is_file() and (resume or s.out is None):
            check_same_run(folder, cfg, run.train)
            return folder, resume, True
        if not resume and s.out is not None:
            raise UserError(f"{folder} already holds a training run; pass --resume to continue it or choose another --out")
        check_same_run(folder, cfg, run.train)
        resume = True
    elif resume and s.out is not None:
        raise UserError(f"--resume: {folder} holds no interrupted training run (no train_state.json)")
    return folder, resume, False


def _model(run: _Run, cfg: ModelConfig, outputs: DecoderModes, train_source: SceneSource,
           selection_source: SceneSource) -> tuple[CoverNetModel, ModelConfig]:
    """The model the run starts with: on a joint kind's trained parts, from a FinetuneStage's frozen-encoder
    checkpoint (trained first when missing), or new."""
    tset = outputs.trajectory_set
    start = None
    if run.stage is not None:
        start = train_with(run.kind, train_source, selection_source, run.settings.stage_start(run.device, run.progress))
        cfg = replace(cfg, parts={"start": f"{start.name}@{weights_digest(start)}"})
    if run.inputs.parts:
        mdl, cfg = on_trained_parts(cfg, tset, run.settings.parts)
    else:
        mdl = CoverNetModel(cfg, tset.trajectories if tset is not None else None)
    if start is not None:
        load_stage_start(mdl, start)
    return mdl, cfg


def _record(run: _Run, tr: Samples, va: Samples, train_source: SceneSource, selection_source: SceneSource,
            tset: Any) -> dict[str, Any]:
    """What the checkpoint's config.json records of the data, the settings and the processes."""
    return {"data": {"train_samples": len(tr.tokens), "val_samples": len(va.tokens),
                     "train_split_size": len(train_source.tokens),
                     "dataroot": str(getattr(train_source, "dataroot", "")),
                     "version": getattr(train_source, "version", None),
                     "train_split": train_source.split, "selection_split": selection_source.split,
                     "future_speed_mps_p1_p99": future_speed_range_mps(tr.future.numpy())},
            "train_config": asdict(run.train), "seed": run.settings.seed,
            "trajectory_set": None if tset is None else {"sha": tset.sha, "size": len(tset), "epsilon_m": tset.epsilon_m,
                                                        "source": tset.source, "label": tset.label},
            "world_size": run.world, "precision": run.settings.precision}
