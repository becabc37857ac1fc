"""The model zoo: a predictor by name, import path or checkpoint folder, trained first when it is missing.

This is the one place that opens datasets for training and turns "the default `joint`" into a checkpoint:
`load_predictor` is what every command calls; `ensure_trained` returns the cached default checkpoint of a
trainable model (training it, and for joint its image and text parts, on first use); `train_model` is
`simeval train`. The built-in trained predictors are the factories `image`, `text`, `text_discrete`, `joint`,
`text_agents` and `joint_agents` below, registered as entry points of `simeval.predictors` in pyproject.toml.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from predictors.encoders import LoraSettings
from predictors.kinds import JOINT_TEXT_PART
from predictors.kinds import KINDS as TRAINABLE
from predictors.models import CoverNetPredictor, load_checkpoint
from predictors.train import (check_finetune, data_fingerprint, decoder_modes, default_folder, folder_overrides, get_profile,
                              is_finished, is_main_process, train)
from predictors.trajectory_sets import TrajectorySet, select_trajectory_set
from scenarios.nuscenes import NuScenesSource, open_split, version_splits
from simeval.errors import UserError
from simeval.predictor import Predictor, accepts, is_import_path, make, names, resolve

_SOURCES: dict[tuple, NuScenesSource] = {}
_LOADED: dict[tuple, Predictor] = {}


def open_source(dataroot: str | None = None, version: str | None = None, split: str | None = None) -> NuScenesSource:
    """The NuScenesSource of a split (the embedded dataset without `dataroot`), opened once per process.

    split: a challenge split or a part of one (scenarios.nuscenes.open_split); None: the one results are
    reported on for this version (val, mini_val on v1.0-mini).
    """
    split = split or version_splits(dataroot, version).evaluation
    key = (str(dataroot) if dataroot else None, version, split)
    if key not in _SOURCES:
        _SOURCES[key] = open_split(dataroot, version, split)
    return _SOURCES[key]


def training_sources(dataroot: str | None, version: str | None) -> tuple[NuScenesSource, NuScenesSource]:
    """(train, selection) sources of a dataroot's version: train / train_val, or on v1.0-mini the two parts of
    mini_train (`scenarios.nuscenes.VersionSplits`); results are reported on a third split."""
    splits = version_splits(dataroot, version)
    return open_source(dataroot, version, splits.train), open_source(dataroot, version, splits.selection)


def finetune_settings(args: Any) -> dict[str, Any]:
    """{"finetune": mode or None, "lora": LoraSettings or None} from the --finetune / --lora-* options (the CLI has
    checked that the LoRA ones come with --finetune lora): what `ensure_trained` and `train` take."""
    finetune = getattr(args, "finetune", None)
    if finetune != "lora":
        return {"finetune": finetune, "lora": None}
    given = {"rank": args.lora_rank, "alpha": args.lora_alpha,
             "targets": tuple(t.strip() for t in args.lora_targets.split(",")) if args.lora_targets else None}
    try:
        return {"finetune": finetune, "lora": LoraSettings(**{k: v for k, v in given.items() if v is not None})}
    except ValueError as exc:
        raise UserError(f"--finetune lora: {exc}") from exc


def ensure_trained(model: str, dataroot: str | None = None, version: str | None = None, modes: int | None = None,
                   profile: str = "default", device: str | None = None, progress: bool = True, seed: int = 0,
                   image_model: str | None = None, text_model: str | None = None, epsilon: float | None = None,
                   trajectory_set: str | Path | None = None, head: str | None = None, precision: str = "fp32",
                   decoder: str | None = None, mtp_modes: int | None = None, finetune: str | None = None,
                   lora: LoraSettings | None = None) -> Path:
    """The cached default checkpoint folder of `model`; trained first (one line, then progress) when missing.

    The trajectory set is the one `modes` / `epsilon` / `trajectory_set` select
    (predictors.trajectory_sets.select_trajectory_set; default 64 modes); `decoder` mtp has `mtp_modes`
    regressed trajectories instead (predictors.train.decoder_modes). Cached under
    `cache_dir()/checkpoints`, keyed by model, profile settings, trajectory-set hash (or mtp<M>) and data.
    `device` and `precision` are `predictors.train.train`'s (device None: cpu, or the launcher's under accelerate);
    so are `finetune` and `lora`, which key the folder too.
    """
    if model not in TRAINABLE:
        raise UserError(f"{model!r} is not a trained model; trained models: {', '.join(TRAINABLE)}")
    check_finetune(model, finetune, lora)
    prof = get_profile(profile)
    train_src, selection_src = training_sources(dataroot, version)
    outputs = decoder_modes(train_src, decoder, mtp_modes, modes, epsilon, trajectory_set)
    folder = default_folder(model, profile, outputs.key, data_fingerprint(train_src, selection_src),
                            folder_overrides(prof, seed=seed, image_model=image_model, text_model=text_model, head=head,
                                             precision=precision, finetune=finetune, lora=lora))
    if is_finished(folder):
        return folder
    if is_main_process():
        tset = outputs.trajectory_set
        what = f"{len(tset)} trajectories, {tset.label}" if tset is not None else f"mtp decoder, {outputs.num_modes} modes"
        print(f"simeval: no trained {model!r} checkpoint for these data yet; training it now ({profile} profile, "
              f"{what}) into {folder}", flush=True)
    return train_model(model, dataroot=dataroot, version=version, profile=profile, modes=modes, epsilon=epsilon,
                       trajectory_set=trajectory_set, device=device, seed=seed, image_model=image_model,
                       text_model=text_model, head=head, progress=progress, precision=precision, decoder=decoder,
                       mtp_modes=mtp_modes, finetune=finetune, lora=lora)


def train_model(model: str, dataroot: str | None = None, version: str | None = None, **options: Any) -> Path:
    """`predictors.train.train` on the training and selection splits of a dataroot (`training_sources`); a joint
    kind's parts (image, and its text kind: text, or text-agents for joint-agents) are trained first if missing,
    for the same trajectory set.

    `options` are those of `predictors.train.train` (profile, modes, epsilon, trajectory_set, head, epochs, ...);
    joint's parts are trained with the same head and decoder (its encoders are theirs, fine-tuned under them).
    """
    parts = None
    if model in JOINT_TEXT_PART:
        part_options = {k: options.get(k) for k in ("profile", "device", "progress", "seed", "modes", "epsilon",
                                                    "trajectory_set", "head", "precision", "decoder", "mtp_modes")
                        if options.get(k) is not None}
        parts = {"image": ensure_trained("image", dataroot, version, image_model=options.get("image_model"), **part_options),
                 "text": ensure_trained(JOINT_TEXT_PART[model], dataroot, version, text_model=options.get("text_model"),
                                        **part_options)}
    return train(model, *training_sources(dataroot, version), parts=parts, **options)


def requested_trajectory_set(dataroot: str | None, version: str | None, modes: int | None,
                             trajectory_set: str | Path | None) -> TrajectorySet:
    """The set --modes or --trajectory-set selects for these data (select_trajectory_set); a file is read without
    opening the dataset."""
    if trajectory_set is not None:
        return select_trajectory_set(None, modes, None, trajectory_set)
    return select_trajectory_set(training_sources(dataroot, version)[0], modes)


def load_predictor(model: str, checkpoint: str | None = None, dataroot: str | None = None, version: str | None = None,
                   modes: int | None = None, device: str = "cpu", batch_size: int = 64,
                   trajectory_set: str | None = None, decoder: str | None = None,
                   mtp_modes: int | None = None, finetune: str | None = None,
                   lora: LoraSettings | None = None) -> Predictor:
    """The predictor `model` names, built once per process.

    model: a registered name (`simeval.predictor.names()`), an import path `package.module:factory`, or a
    checkpoint folder. A trainable name without `checkpoint` loads its cached default checkpoint for the set
    `modes` / `trajectory_set` select (trained first when missing); with `checkpoint` that folder, which must
    hold a `model` model (and, when `modes` or `trajectory_set` is given, be trained for that set: UserError
    naming both sets; without them it uses its own set). `decoder` / `mtp_modes` (predictors.decoders) pick
    the default checkpoint of that decoder, or must be the checkpoint's; so do `finetune` / `lora` (how its encoder
    trained: `finetune_settings`; a missing default one trains on first use). Other factories receive `checkpoint`, `dataroot`,
    `version`, `modes`, `trajectory_set`, `device`, `batch_size` as keyword arguments they may ignore; one that
    does not take `checkpoint` refuses it.
    """
    key = (model, checkpoint, dataroot, version, modes, device, batch_size, trajectory_set, decoder, mtp_modes,
           finetune, lora)
    if key not in _LOADED:
        _LOADED[key] = _load(model, checkpoint, dataroot, version, modes, device, batch_size, trajectory_set,
                             _trained_variant(model, decoder, mtp_modes, finetune, lora))
    return _LOADED[key]


def _trained_variant(model: str, decoder: str | None, mtp_modes: int | None, finetune: str | None,
                     lora: LoraSettings | None) -> dict[str, Any]:
    """The given decoder / fine-tuning options as keyword arguments (None left out); UserError when `model` is not
    a trained one, which has none of them."""
    variant = {k: v for k, v in (("decoder", decoder), ("mtp_modes", mtp_modes), ("finetune", finetune), ("lora", lora))
               if v is not None}
    if variant and model not in TRAINABLE and not Path(model).expanduser().is_dir():
        option = "--decoder" if decoder is not None or mtp_modes is not None else "--finetune"
        raise UserError(f"{option}: predictor {model!r} is not trained and has no "
                        f"{'decoder' if option == '--decoder' else 'encoder to fine-tune'}; use it with {', '.join(TRAINABLE)}")
    return variant


def _load(model: str, checkpoint: str | None, dataroot: str | None, version: str | None, modes: int | None,
          device: str, batch_size: int, trajectory_set: str | None, variant: dict[str, Any]) -> Predictor:
    if checkpoint is not None and not Path(checkpoint).is_dir():
        raise UserError(f"--checkpoint {checkpoint}: no such checkpoint folder")
    if model not in names() and not is_import_path(model):
        if Path(model).expanduser().is_dir():
            return load_checkpoint(Path(model).expanduser(), device=device, batch_size=batch_size, **variant)
        resolve(model)  # raises the unknown-name error
    if model in TRAINABLE:
        if checkpoint is not None:
            # --checkpoint alone uses the checkpoint's own trajectory set; a set given beside it must be that one
            given = modes is not None or trajectory_set is not None
            expect = {"trajectory_set": requested_trajectory_set(dataroot, version, modes, trajectory_set)} if given else {}
            return load_checkpoint(checkpoint, device=device, batch_size=batch_size, model=model, **expect, **variant)
        return make(model, dataroot=dataroot, version=version, modes=modes, trajectory_set=trajectory_set,
                    device=device, batch_size=batch_size, **variant)
    if checkpoint is not None and not accepts(resolve(model), "checkpoint"):
        raise UserError(f"--checkpoint: predictor {model!r} takes no checkpoint (it is not trained); "
                        f"leave --checkpoint out, or use it with {', '.join(TRAINABLE)}")
    return make(model, checkpoint=checkpoint, dataroot=dataroot, version=version, modes=modes,
                trajectory_set=trajectory_set, device=device, batch_size=batch_size)


def load_row(row, profile: str = "default", checkpoint_dir: str | Path | None = None, dataroot: str | None = None,
             version: str | None = None, modes: int | None = None, device: str = "cpu", batch_size: int = 64,
             trajectory_set: str | None = None, checkpoint: str | None = None, decoder: str | None = None,
             mtp_modes: int | None = None, finetune: str | None = None, lora: LoraSettings | None = None) -> Predictor:
    """The predictor of a Table I row (`simeval.app.table_i.Row`) under `profile`.

    A trained row uses its own set size (row.modes) or else `modes` / `trajectory_set`, and is trained on first
    use with its encoders and head: into `checkpoint_dir`/<row.slug> when a checkpoint folder is given there (a
    finished one there is loaded as it is), else into the cache (`ensure_trained`). Other rows, and the default
    profile's plain rows, load as `load_predictor` does. `decoder` / `mtp_modes` / `finetune` / `lora`: those of a
    trained row (UserError for another).
    """
    custom = row.image_model or row.text_model or row.head or row.modes
    variant = _trained_variant(row.model, decoder, mtp_modes, finetune, lora)
    if not row.trained or checkpoint is not None or (profile == "default" and not custom and checkpoint_dir is None):
        return load_predictor(row.model, checkpoint, dataroot=dataroot, version=version, modes=modes, device=device,
                              batch_size=batch_size, trajectory_set=trajectory_set, **variant)
    key = ("row", row, profile, str(checkpoint_dir), dataroot, version, modes, device, batch_size, trajectory_set,
           decoder, mtp_modes, finetune, lora)
    if key not in _LOADED:  # built once per process, as load_predictor's
        _LOADED[key] = _load_trained_row(row, profile, checkpoint_dir, dataroot, version, row.modes or modes, device,
                                         batch_size, None if row.modes else trajectory_set, variant)
    return _LOADED[key]


def _load_trained_row(row, profile: str, checkpoint_dir: str | Path | None, dataroot: str | None, version: str | None,
                      modes: int | None, device: str, batch_size: int, trajectory_set: str | None,
                      variant: dict[str, Any]) -> Predictor:
    options = dict(profile=profile, modes=modes, trajectory_set=trajectory_set, device=device,
                   image_model=row.image_model, text_model=row.text_model, head=row.head, **variant)
    if checkpoint_dir is None:
        folder = ensure_trained(row.model, dataroot, version, **options)
    else:
        folder = Path(checkpoint_dir).expanduser() / row.slug
        if not is_finished(folder):
            if is_main_process():
                print(f"simeval: no finished checkpoint in {folder}; training {row.label} ({row.model}, {profile} "
                      "profile) there now", flush=True)
            train_model(row.model, dataroot=dataroot, version=version, out=folder, **options)
    return load_checkpoint(folder, device=device, batch_size=batch_size, model=row.model, **variant)


def _trained(kind: str):
    def factory(dataroot: str | None = None, version: str | None = None, modes: int | None = None,
                trajectory_set: str | None = None, device: str = "cpu", batch_size: int = 64,
                decoder: str | None = None, mtp_modes: int | None = None, finetune: str | None = None,
                lora: LoraSettings | None = None) -> CoverNetPredictor:
        folder = ensure_trained(kind, dataroot=dataroot, version=version, modes=modes, trajectory_set=trajectory_set,
                                device=device, decoder=decoder, mtp_modes=mtp_modes, finetune=finetune, lora=lora)
        return load_checkpoint(folder, device=device, batch_size=batch_size, model=kind)

    factory.__name__ = kind.replace("-", "_")
    factory.__doc__ = f"The cached default {kind!r} checkpoint of the data and set (trained first when missing)."
    return factory


# the entry points of the built-in trained predictors (pyproject.toml, group simeval.predictors)
image = _trained("image")
text = _trained("text")
text_discrete = _trained("text-discrete")
joint = _trained("joint")
text_agents = _trained("text-agents")
joint_agents = _trained("joint-agents")
