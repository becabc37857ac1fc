"""The model a command asks for: one `ModelRequest`, built once from its arguments and passed whole.

A request names the predictor (a registered name, an import path or a checkpoint folder) and every option that
picks or trains its checkpoint: checkpoint folder, trajectory set, decoder, fine-tuning, LoRA, the data a default
checkpoint trains on, and where it runs. `ModelRequest.from_args(args)` reads it from a command's options;
`simeval.app.zoo.load_predictor(request)` turns it into the loaded predictor, trained on first use; `to_settings()`
is what run.json records of it. It is a frozen dataclass of plain values: it pickles into process-pool and Ray
workers and is a key of the zoo's per-process cache.

Adding an option: a field here, read in `from_args`, listed in `training_options()` when `predictors.train.train`
takes it (and in `SETTINGS_KEYS` when a run's --resume must compare it); the code that uses it reads the field.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Protocol, runtime_checkable

from predictors.encoders import LoraSettings
from simeval.errors import UserError

# what run.json records of the --model's request, the keys runs had before the request existed (--resume compares them)
SETTINGS_KEYS = ("checkpoint", "trajectory_set", "decoder", "mtp_modes", "finetune", "lora")


@dataclass(frozen=True)
class ModelRequest:
    """One predictor and the options that pick (and, missing, train) its checkpoint.

    model:          a registered name (`simeval.predictor.names()`), an import path `package.module:factory`, or a
                    checkpoint folder.
    checkpoint:     trained checkpoint folder (None: the cached default, trained on first use).
    trajectory_set: an official-format trajectory-set file; modes: the set's size (None: the default, or the
                    checkpoint's own).
    decoder / mtp_modes: the trained model's decoder (predictors.decoders; None: its default, or the checkpoint's).
    finetune / lora: how its encoder trained (--finetune, the --lora-* settings; None: the profile's).
    device / batch_size: where and in what batches it predicts (device None: cpu; for training the launcher's).
    dataroot / version: the data its default checkpoint trains on (None: the embedded dataset).
    """

    model: str
    checkpoint: str | None = None
    trajectory_set: str | None = None
    modes: int | None = None
    decoder: str | None = None
    mtp_modes: int | None = None
    finetune: str | None = None
    lora: LoraSettings | None = None
    device: str | None = None
    batch_size: int = 64
    dataroot: str | None = None
    version: str | None = None

    @classmethod
    def from_args(cls, args: Any, model: str | None = None) -> ModelRequest:
        """The request of a command's options (those it does not have stay None); `model`: instead of --model.
        UserError for LoRA settings the encoder cannot take (the CLI checked that they come with --finetune lora)."""
        given = vars(args)
        options = {f.name: given[f.name] for f in fields(cls) if given.get(f.name) is not None and f.name != "lora"}
        if model is not None:
            options["model"] = model
        return cls(**options, lora=_lora_of(args))

    @classmethod
    def of(cls, base: str | ModelRequest, /, **options: Any) -> ModelRequest:
        """`base` as a request: a name with `options` as its fields, or a request with `options` replaced."""
        if isinstance(base, ModelRequest):
            return replace(base, **options) if options else base
        return cls(base, **options)

    @property
    def name(self) -> str:
        """The policy's name in episode rows and tables."""
        return self.model

    @property
    def load_device(self) -> str:
        return self.device or "cpu"

    def baseline(self, model: str) -> ModelRequest:
        """The request of another predictor of the same run (a baseline): the same data, device and batch size, its
        own default checkpoint (none of this request's checkpoint, set, decoder or fine-tuning options)."""
        return ModelRequest(model, device=self.device, batch_size=self.batch_size, dataroot=self.dataroot,
                            version=self.version)

    def training_options(self) -> dict[str, Any]:
        """The keyword arguments of `predictors.train.train` this request sets (the rest are the profile's)."""
        return {"modes": self.modes, "trajectory_set": self.trajectory_set, "device": self.device,
                "decoder": self.decoder, "mtp_modes": self.mtp_modes, "finetune": self.finetune, "lora": self.lora}

    def to_settings(self) -> dict[str, Any]:
        """What run.json records of the request (SETTINGS_KEYS; JSON: the LoRA settings as a dict)."""
        values = {"checkpoint": self.checkpoint, "trajectory_set": self.trajectory_set, "decoder": self.decoder,
                  "mtp_modes": self.mtp_modes, "finetune": self.finetune, "lora": self.lora}
        return {k: (asdict(v) if isinstance(v, LoraSettings) else v) for k, v in values.items()}

    @classmethod
    def from_settings(cls, model: str, settings: dict[str, Any], **options: Any) -> ModelRequest:
        """The request `to_settings` recorded (with `options`, e.g. the device, which run.json does not hold)."""
        recorded = {k: settings.get(k) for k in SETTINGS_KEYS}
        return cls(model, **{**recorded, "lora": LoraSettings.from_json(recorded["lora"])}, **options)


@runtime_checkable
class PredictorRequest(Protocol):
    """What an episode drives with, as `simeval.app.zoo.load_predictor` takes it: a ModelRequest, or a request
    that loads itself (`load()`: `simeval nuscenes`'s BatchPrediction, a Table I row's); `name` is the policy's
    name in rows. Picklable, so a worker loads the predictor itself."""

    @property
    def name(self) -> str: ...


def _lora_of(args: Any) -> LoraSettings | None:
    """The --lora-* settings under --finetune lora (their defaults where not given); None otherwise."""
    if getattr(args, "finetune", None) != "lora":
        return None
    targets = getattr(args, "lora_targets", None)
    given = {"rank": getattr(args, "lora_rank", None), "alpha": getattr(args, "lora_alpha", None),
             "targets": tuple(t.strip() for t in targets.split(",")) if targets else None}
    try:
        return LoraSettings(**{k: v for k, v in given.items() if v is not None})
    except ValueError as exc:
        raise UserError(f"--finetune lora: {exc}") from exc
