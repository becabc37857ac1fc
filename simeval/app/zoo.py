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

from predictors.kinds import JOINT_TEXT_PART
from predictors.kinds import KINDS as TRAINABLE
from predictors.models import CoverNetPredictor, load_checkpoint
from predictors.train import (check_finetune, data_fingerprint, decoder_modes, default_folder, folder_overrides, get_profile,
                              is_finished, is_main_process, train)
from predictors.trajectory_sets import TrajectorySet, select_trajectory_set
from scenarios.embedded import embedded_root
from scenarios.nuscenes import NuScenesSource, open_split, version_splits
from simeval.app.executors import worker_setup
from simeval.app.request import ModelRequest, PredictorRequest
from simeval.errors import UserError
from simeval.predictor import Predictor, accepts, is_import_path, make, names, resolve

_SOURCES: dict[tuple, NuScenesSource] = {}
_LOADED: dict[Any, Predictor] = {}  # ModelRequest (or a Table I row's key) -> its predictor


def _loaded_checkpoint(folder: str | Path, **options: Any) -> CoverNetPredictor:
    """load_checkpoint, as a load each worker process repeats (`worker_setup`; the training of a missing
    checkpoint before it is not one)."""
    with worker_setup():
        return load_checkpoint(folder, **options)


def _made(model: str, **options: Any) -> Predictor:
    """simeval.predictor.make, as a load each worker process repeats (`worker_setup`)."""
    with worker_setup():
        return make(model, **options)


def open_source(dataroot: str | None = None, version: str | None = None, split: str | None = None) -> NuScenesSource:
    """The NuScenesSource of a split (the embedded dataset without `dataroot`), opened once per process.

    split: a challenge split or a part of one (scenarios.nuscenes.open_split); None: the one results are
    reported on for this version (val, mini_val on v1.0-mini).
    """
    split = split or version_splits(dataroot, version).evaluation
    # the embedded dataset by where it lives: another SIMEVAL_HOME is another dataset (and an unwritable one is said)
    key = (str(dataroot) if dataroot else str(embedded_root()), version, split)
    if key not in _SOURCES:
        with worker_setup():  # each worker opens the split too
            _SOURCES[key] = open_split(dataroot, version, split)
    return _SOURCES[key]


def training_sources(dataroot: str | None, version: str | None) -> tuple[NuScenesSource, NuScenesSource]:
    """(train, selection) sources of a dataroot's version: train / train_val, or on v1.0-mini the two parts of
    mini_train (`scenarios.nuscenes.VersionSplits`); results are reported on a third split."""
    splits = version_splits(dataroot, version)
    return open_source(dataroot, version, splits.train), open_source(dataroot, version, splits.selection)


def ensure_trained(model: str | ModelRequest, dataroot: str | None = None, version: str | None = None, *,
                   profile: str = "default", progress: bool = True, seed: int = 0, image_model: str | None = None,
                   text_model: str | None = None, epsilon: float | None = None, head: str | None = None,
                   precision: str = "fp32", **request: Any) -> Path:
    """The cached default checkpoint folder of a trainable model's request; trained first (one line, then
    progress) when missing.

    model: a ModelRequest, or a name with the request's fields as keywords (`dataroot`, `version`, `modes`,
    `trajectory_set`, `decoder`, ...; simeval.app.request.ModelRequest). The trajectory set is the one its `modes` /
    `trajectory_set` (or `epsilon`) select (predictors.trajectory_sets.select_trajectory_set; default 64 modes);
    decoder mtp has `mtp_modes` regressed trajectories instead (predictors.train.decoder_modes). Cached under
    `cache_dir()/checkpoints`, keyed by model, profile settings, trajectory-set hash (or mtp<M>), fine-tuning and
    data. The other keywords are `predictors.train.train`'s (device None: cpu, or the launcher's under accelerate).
    """
    given = {k: v for k, v in (("dataroot", dataroot), ("version", version)) if v is not None}
    req = model if isinstance(model, ModelRequest) and not (given or request) else ModelRequest.of(model, **given, **request)
    if req.model not in TRAINABLE:
        raise UserError(f"{req.model!r} is not a trained model; trained models: {', '.join(TRAINABLE)}")
    check_finetune(req.model, req.finetune, req.lora)
    prof = get_profile(profile)
    train_src, selection_src = training_sources(req.dataroot, req.version)
    outputs = decoder_modes(train_src, req.decoder, req.mtp_modes, req.modes, epsilon, req.trajectory_set)
    folder = default_folder(req.model, profile, outputs.key, data_fingerprint(train_src, selection_src),
                            folder_overrides(prof, seed=seed, image_model=image_model, text_model=text_model, head=head,
                                             precision=precision, finetune=req.finetune, lora=req.lora))
    if is_finished(folder):
        return folder
    if is_main_process():
        tset = outputs.trajectory_set
        what = f"{len(tset)} trajectories, {tset.label}" if tset is not None else f"mtp decoder, {outputs.num_modes} modes"
        print(f"simeval: no trained {req.model!r} checkpoint for these data yet; training it now ({profile} profile, "
              f"{what}) into {folder}", flush=True)
    return train_model(req.model, dataroot=req.dataroot, version=req.version, profile=profile, epsilon=epsilon,
                       seed=seed, image_model=image_model, text_model=text_model, head=head, progress=progress,
                       precision=precision, **req.training_options())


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
                        if options.get(k) is not None}  # the parts train frozen: not the joint's fine-tuning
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


def load_predictor(request: str | PredictorRequest, checkpoint: str | None = None, **fields: Any) -> Predictor:
    """The predictor of a request (simeval.app.request.ModelRequest; or a name, with the request's fields as
    keywords), built once per process: the one function that turns a request into a loaded predictor (another
    PredictorRequest, a Table I row's, loads itself: `request.load()`).

    model: a registered name (`simeval.predictor.names()`), an import path `package.module:factory`, or a
    checkpoint folder. A trainable name without `checkpoint` loads its cached default checkpoint for the set
    `modes` / `trajectory_set` select (trained first when missing: `ensure_trained`); with `checkpoint` that
    folder, which must hold a `model` model (and, when `modes` or `trajectory_set` is given, be trained for that
    set: UserError naming both sets; without them it uses its own set). `decoder` / `mtp_modes` pick the default
    checkpoint of that decoder, or must be the checkpoint's; so do `finetune` / `lora`. Other factories receive
    `checkpoint`, `dataroot`, `version`, `modes`, `trajectory_set`, `device`, `batch_size` as keyword arguments
    they may ignore; one that does not take `checkpoint` refuses it.
    """
    if not isinstance(request, (str, ModelRequest)):
        return request.load()
    given = {"checkpoint": checkpoint, **fields} if checkpoint is not None else fields
    req = request if isinstance(request, ModelRequest) and not given else ModelRequest.of(request, **given)
    if req not in _LOADED:
        _LOADED[req] = _load(req, _trained_variant(req.model, req))
    return _LOADED[req]


def _trained_variant(model: str, request: ModelRequest) -> dict[str, Any]:
    """The request's decoder / fine-tuning options given (None left out): what a trained checkpoint must match;
    UserError when `model` is not a trained one, which has none of them."""
    variant = {k: v for k, v in (("decoder", request.decoder), ("mtp_modes", request.mtp_modes),
                                 ("finetune", request.finetune), ("lora", request.lora)) if v is not None}
    check_trained_options(model, variant)
    return variant


def check_trained_options(model: str, variant: dict[str, Any]) -> None:
    """UserError when decoder or fine-tuning options (`variant`: those given, by field name) come with a `model`
    that is not a trained one (neither a trainable kind nor a checkpoint folder): it has neither."""
    if variant and model not in TRAINABLE and not Path(model).expanduser().is_dir():
        option = "--decoder" if "decoder" in variant or "mtp_modes" in variant else "--finetune"
        raise UserError(f"{option}: predictor {model!r} is not trained and has no "
                        f"{'decoder' if option == '--decoder' else 'encoder to fine-tune'}; use it with {', '.join(TRAINABLE)}")


def _load(req: ModelRequest, variant: dict[str, Any]) -> Predictor:
    model, checkpoint, device, batch_size = req.model, req.checkpoint, req.load_device, req.batch_size
    if checkpoint is not None and not Path(checkpoint).is_dir():
        raise UserError(f"--checkpoint {checkpoint}: no such checkpoint folder")
    if model not in names() and not is_import_path(model):
        if Path(model).expanduser().is_dir():
            return _loaded_checkpoint(Path(model).expanduser(), device=device, batch_size=batch_size, **variant)
        resolve(model)  # raises the unknown-name error
    if model in TRAINABLE:
        if checkpoint is not None:
            # --checkpoint alone uses the checkpoint's own trajectory set; a set given beside it must be that one
            given = req.modes is not None or req.trajectory_set is not None
            expect = ({"trajectory_set": requested_trajectory_set(req.dataroot, req.version, req.modes, req.trajectory_set)}
                      if given else {})
            return _loaded_checkpoint(checkpoint, device=device, batch_size=batch_size, model=model, **expect, **variant)
        return _loaded_checkpoint(ensure_trained(req), device=device, batch_size=batch_size, model=model)
    if checkpoint is not None and not accepts(resolve(model), "checkpoint"):
        raise UserError(f"--checkpoint: predictor {model!r} takes no checkpoint (it is not trained); "
                        f"leave --checkpoint out, or use it with {', '.join(TRAINABLE)}")
    return _made(model, checkpoint=checkpoint, dataroot=req.dataroot, version=req.version, modes=req.modes,
                trajectory_set=req.trajectory_set, device=device, batch_size=batch_size)


def load_row(row, request: ModelRequest, profile: str = "default", checkpoint_dir: str | Path | None = None) -> Predictor:
    """The predictor of a Table I row (`simeval.app.table_i.Row`) under `profile`, with the request's options
    (its model is the row's).

    A trained row uses its own set size (row.modes) or else the request's `modes` / `trajectory_set`, and is
    trained on first use with its encoders and head: into `checkpoint_dir`/<row.slug> when a checkpoint folder is
    given there (a finished one there is loaded as it is), else into the cache (`ensure_trained`). Other rows, and
    the default profile's plain rows, load as `load_predictor` does. The request's decoder / fine-tuning options:
    those of a trained row (UserError for another).
    """
    request = ModelRequest.of(request, model=row.model)
    custom = row.image_model or row.text_model or row.head or row.modes
    variant = _trained_variant(row.model, request)
    if not row.trained or request.checkpoint is not None or (profile == "default" and not custom and checkpoint_dir is None):
        return load_predictor(request)
    key = ("row", row, profile, str(checkpoint_dir), request)
    if key not in _LOADED:  # built once per process, as load_predictor's
        if row.modes:
            request = ModelRequest.of(request, modes=row.modes, trajectory_set=None)
        _LOADED[key] = _load_trained_row(row, profile, checkpoint_dir, request, variant)
    return _LOADED[key]


def _load_trained_row(row, profile: str, checkpoint_dir: str | Path | None, request: ModelRequest,
                      variant: dict[str, Any]) -> Predictor:
    options = dict(profile=profile, image_model=row.image_model, text_model=row.text_model, head=row.head)
    if checkpoint_dir is None:
        folder = ensure_trained(request, **options)
    else:
        folder = Path(checkpoint_dir).expanduser() / row.slug
        if not is_finished(folder):
            if is_main_process():
                print(f"simeval: no finished checkpoint in {folder}; training {row.label} ({row.model}, {profile} "
                      "profile) there now", flush=True)
            train_model(row.model, dataroot=request.dataroot, version=request.version, out=folder, **options,
                        **request.training_options())
    return _loaded_checkpoint(folder, device=request.load_device, batch_size=request.batch_size, model=row.model, **variant)


def _trained(kind: str):
    def factory(**fields: Any) -> CoverNetPredictor:
        return load_predictor(ModelRequest(kind, **fields))

    factory.__name__ = kind.replace("-", "_")
    factory.__doc__ = (f"The cached default {kind!r} checkpoint of the data and set (trained first when missing); "
                       "keywords: simeval.app.request.ModelRequest's fields.")
    return factory


# the entry points of the built-in trained predictors (pyproject.toml, group simeval.predictors)
image = _trained("image")
text = _trained("text")
text_discrete = _trained("text-discrete")
joint = _trained("joint")
text_agents = _trained("text-agents")
joint_agents = _trained("joint-agents")
