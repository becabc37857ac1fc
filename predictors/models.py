"""CoverNet-style image / text / joint predictors: model configs, the network, checkpoints and the Predictor.

A model is an encoder (image, text, or both frozen and blended for `joint`)
followed by a head (predictors.covernet: the encoder's Hugging Face `linear`
classifier head, or the devkit's `covernet` head) and a decoder
(predictors.decoders: `covernet` logits over a fixed trajectory set, or `mtp`
regressed trajectories with their logits, no set). A checkpoint is a folder with `model.safetensors`
(every trained tensor and the trajectory set, if any; layers kept as pre-trained are
not stored but named, with a digest, in the config) and `config.json` (model
kind, encoders, head, decoder and its number of modes, prompt type, trajectory-set hash, profile, data
fingerprint, training record). `load_checkpoint` refuses a checkpoint that does not match
what the caller expects and says which part differs.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from predictors.covernet import HeadConfig, build_head
from predictors.decoders import DECODERS
from predictors.encoders import ImageEncoder, ImageEncoderConfig, LoraSettings, TextEncoder, TextEncoderConfig, finetune_mode
from predictors.inputs import INPUTS, prompt_function  # noqa: F401 (prompt_function: the shell's import)
from predictors.kinds import DECODER_NAMES, KINDS
from predictors.trajectory_sets import TrajectorySet, set_label
from simeval.errors import UserError
from simeval.predictor import Prediction, Predictor
from simeval.storage import replacing, write_atomic
from simeval.scene import Scene

FORMAT = "simeval-covernet-1"


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a trained model (the joint model nests the image and text sub-configs)."""

    model: str  # one of predictors.kinds.KINDS: "image", "text", "text-discrete", "joint", "text-agents", ...
    num_modes: int  # modes K: the trajectory set's size (covernet decoder), or MTP's M regressed trajectories
    trajectory_set_sha: str  # TrajectorySet.sha of the set the head classifies over ("" for mtp: it has none)
    epsilon_m: float | None = None  # [m] cover tolerance of the set (None when unknown)
    image: ImageEncoderConfig | None = None  # image and joint models
    text: TextEncoderConfig | None = None  # text, text-discrete and joint models
    head: HeadConfig = field(default_factory=HeadConfig)  # which head, and the covernet head's layers
    blend_dim: int = 0  # joint: width of the dense layer that blends the two frozen embeddings
    profile: str = "default"  # training profile the checkpoint came from
    data_fingerprint: str = ""  # fingerprint of the training and selection data (predictors.train.data_fingerprint)
    parts: dict[str, str] = field(default_factory=dict)  # joint: {"image": digest, "text": digest} of its sub-models;
    #                                                      a FinetuneStage: {"start": digest} of the checkpoint it began from
    decoder: str = "covernet"  # predictors.decoders.DECODERS (checkpoints written before decoders were: covernet)

    def __post_init__(self) -> None:
        if self.decoder not in DECODER_NAMES:
            raise ValueError(f"ModelConfig.decoder: expected one of {DECODER_NAMES}, got {self.decoder!r}")
        if self.decoder == "mtp" and self.trajectory_set_sha:
            raise ValueError(f"ModelConfig: the mtp decoder has no trajectory set, got hash {self.trajectory_set_sha!r}")
        if self.num_modes < 1:
            raise ValueError(f"ModelConfig.num_modes: expected at least 1, got {self.num_modes!r}")
        if self.model not in INPUTS:
            raise ValueError(f"ModelConfig.model: expected one of {KINDS}, got {self.model!r}")
        inputs = INPUTS[self.model]
        if inputs.reads_image and self.image is None:
            raise ValueError(f"ModelConfig: model {self.model!r} needs an image encoder config")
        if inputs.reads_text and self.text is None:
            raise ValueError(f"ModelConfig: model {self.model!r} needs a text encoder config")
        if inputs.prompt is not None and self.text.prompt != inputs.prompt:
            raise ValueError(f"ModelConfig: model {self.model!r} uses {inputs.prompt} prompts, got {self.text.prompt!r}")
        if inputs.blends and self.blend_dim <= 0:
            raise ValueError(f"ModelConfig.blend_dim: the joint model needs a positive width, got {self.blend_dim!r}")

    @property
    def prompt(self) -> str | None:
        return self.text.prompt if self.text is not None else None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: dict[str, Any]) -> "ModelConfig":
        d = dict(d)
        for part, cls in (("image", ImageEncoderConfig), ("text", TextEncoderConfig)):
            sub = d.get(part)
            d[part] = cls(**{**sub, "lora": LoraSettings.from_json(sub.get("lora"))}) if sub else None
        head = dict(d.get("head") or {})
        if "hidden" in head:
            head["hidden"] = tuple(head["hidden"])
        d["head"] = HeadConfig(**head)
        return ModelConfig(**d)


class CoverNetModel(nn.Module):
    """Encoder(s) + head + decoder. `forward(features, state, targets=None) -> (head output (B, W), loss or None)`;
    `modes(output)` reads the output as trajectories (B, K, 12, 2) and logits (B, K) (predictors.decoders).

    What the model reads and how its scenes become `features` (a list of per-sample frozen-stage tensors) is its
    kind's input object, `self.inputs` (predictors.inputs: image, text or joint, whose features are the
    concatenated frozen image and text embeddings).
    `trajectory_set` (K, 12, 2) [m] for the covernet decoder, None for mtp.
    pretrained=False builds the encoders' architectures alone (no weights read), for counting parameters.
    """

    def __init__(self, config: ModelConfig, trajectory_set: np.ndarray | None, pretrained: bool = True) -> None:
        super().__init__()
        self.config = config
        self.inputs = INPUTS[config.model]
        self.decoder = DECODERS[config.decoder]
        if config.decoder == "covernet":
            traj = torch.tensor(np.array(trajectory_set, dtype=np.float32))
            if traj.shape != (config.num_modes, 12, 2):
                raise ValueError(f"CoverNetModel: trajectory set of shape {tuple(traj.shape)} does not match num_modes {config.num_modes}")
        elif trajectory_set is not None:
            raise ValueError(f"CoverNetModel: the {config.decoder} decoder takes no trajectory set")
        else:
            traj = None
        self.register_buffer("trajectory_set", traj)  # (K, 12, 2), or None
        self.image = ImageEncoder(config.image, pretrained) if config.image is not None else None
        self.text = TextEncoder(config.text, pretrained) if config.text is not None else None
        self.blend, embed_dim, layout = self.inputs.build(self)
        self.head = build_head(config.head, embed_dim, self.decoder.output_width(config.num_modes), layout)
        self._identity: str | None = None

    def parameter_counts(self) -> dict[str, Any]:
        """{"parameters": all, "trainable": those that train, "parts": {image, text, blend, head: all of each}}."""
        parts = {name: sum(p.numel() for p in part.parameters())
                 for name, part in (("image", self.image), ("text", self.text), ("blend", self.blend), ("head", self.head))
                 if part is not None}
        return {"parameters": sum(p.numel() for p in self.parameters()),
                "trainable": sum(p.numel() for p in self.parameters() if p.requires_grad), "parts": parts}

    # -- what is kept as pre-trained ----------------------------------------------------------

    def is_pretrained(self, key: str) -> bool:
        """True for the state_dict keys left as pre-trained (frozen encoder weights, the base under LoRA adapters),
        which checkpoints do not store: the config names the pre-trained model they come from."""
        for name, encoder in (("image", self.image), ("text", self.text)):
            if encoder is not None and key.startswith(f"{name}."):
                return encoder.is_pretrained(key[len(name) + 1:])
        return False

    def trained_state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor except those left as pre-trained."""
        return {k: v for k, v in self.state_dict().items() if not self.is_pretrained(k)}

    def train(self, mode: bool = True) -> "CoverNetModel":
        super().train(mode)
        for module in self.inputs.frozen_modules(self):
            module.eval()
        return self

    # -- frozen part: scenes -> per-sample tensors, cached when frozen -----------------------------

    def frozen_identity(self) -> str | None:
        """Identity of this model's frozen part for the feature cache (None when it is not worth caching); fixed once
        the model is built (a joint model's digests its encoders' weights once)."""
        if self._identity is None:
            self._identity = self.inputs.cache_key(self)
        return self._identity

    def frozen_features(self, scenes: Sequence[Scene], use_cache: bool = True, cache_root: Path | None = None) -> list[torch.Tensor]:
        """Per-sample frozen-part tensors for `scenes` (raster / prompt built here)."""
        return self.inputs.features(self, scenes, use_cache, cache_root)

    # -- trainable part + head --------------------------------------------------------------------------

    def embed(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        """list of frozen-part tensors -> (B, D) embedding fed to the head."""
        return self.inputs.embed(self, features)

    def forward(self, features: Sequence[torch.Tensor], state: torch.Tensor,
                targets: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """features: B frozen-part tensors; state (B, 3); targets (B, 12, 2) [m] -> head output (B, W), loss."""
        emb = self.embed(features)  # (B, D)
        output = self.head(emb.float(), state.to(emb.device).float())  # (B, W)
        loss = None if targets is None else self.decoder.loss(output, targets.to(output.device).float(), self.trajectory_set)
        return output, loss

    def modes(self, output: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, W) head output -> trajectories (B, K, 12, 2) [m] agent frame, logits (B, K)."""
        return self.decoder.modes(output, self.trajectory_set)


def state_tensor(scenes: Sequence[Scene]) -> torch.Tensor:
    """(B, 3) agent state: speed [m/s], acceleration [m/s^2], yaw rate [rad/s]."""
    return torch.from_numpy(np.stack([s.target.state_vector for s in scenes]))


# --- checkpoints ------------------------------------------------------------------------------------


def save_checkpoint(folder: str | Path, model: CoverNetModel, extra: dict[str, Any] | None = None,
                    weights_name: str = "model.safetensors") -> Path:
    """Write `weights_name` (trained tensors) and config.json into `folder`, atomically; returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.trained_state_dict().items()}
    with replacing(folder / weights_name) as tmp:
        save_file(tensors, str(tmp), metadata={"format": FORMAT})
    if weights_name == "model.safetensors":
        cfg = {"format": FORMAT, **model.config.to_json(), "pretrained": _pretrained_record(model), **(extra or {})}
        write_atomic(folder / "config.json", json.dumps(cfg, indent=2, sort_keys=True))
    return folder


def _pretrained_record(model: CoverNetModel) -> dict[str, str]:
    out = {}
    if model.image is not None:
        out["image"] = f"{model.config.image.model}@{model.image.base_digest}"
    if model.text is not None:
        out["text"] = f"{model.config.text.model}@{model.text.base_digest}"
    return out


REQUIRED_CONFIG_KEYS = ("model", "num_modes", "trajectory_set_sha")


def damaged(folder: Path, what: str) -> UserError:
    """The one message of a checkpoint that cannot be read."""
    return UserError(f"checkpoint {folder} is damaged: {what}; retrain it (simeval train) or re-download it")


def read_config(folder: str | Path) -> dict[str, Any]:
    """The config.json of a checkpoint folder (UserError when the folder is not a checkpoint or is damaged)."""
    folder = Path(folder)
    path = folder / "config.json"
    if not path.is_file() or not (folder / "model.safetensors").is_file():
        raise UserError(f"{folder}: not a simeval checkpoint (expected config.json and model.safetensors in it)")
    try:
        cfg = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise damaged(folder, f"config.json is unreadable ({exc})") from exc
    if not isinstance(cfg, dict):
        raise damaged(folder, f"config.json holds a {type(cfg).__name__}, not an object")
    if cfg.get("format") != FORMAT:
        raise UserError(f"{path}: unknown checkpoint format {cfg.get('format')!r} (expected {FORMAT})")
    missing = [k for k in REQUIRED_CONFIG_KEYS if k not in cfg]
    if missing:
        raise damaged(folder, f"config.json lacks {', '.join(missing)}")
    return cfg


def decoder_of(cfg: dict[str, Any]) -> str:
    """The decoder of a checkpoint config (covernet for checkpoints written before decoders were)."""
    return cfg.get("decoder") or "covernet"


def trajectory_set_label(cfg: dict[str, Any]) -> str:
    """What the set of a checkpoint config is called (TrajectorySet.label as its training recorded it),
    "unrecorded set" for a checkpoint written without a training record, or what an mtp model has instead."""
    if decoder_of(cfg) == "mtp":
        return f"none (MTP: {cfg['num_modes']} regressed trajectories)"
    record = cfg.get("trajectory_set") or {}
    if record.get("label"):
        return record["label"]
    if record.get("source"):  # recorded before labels were: a greedy cover's source says so, a file's is its path
        return set_label(record["source"], record.get("epsilon_m"), not record["source"].startswith("greedy cover"))
    return "unrecorded set"


def checkpoint_finetune(cfg: dict[str, Any]) -> tuple[str, LoraSettings | None, bool]:
    """How a checkpoint config's encoder trained: (--finetune mode, its LoRA settings, whether it is a joint model,
    whose encoders are its trained parts', frozen under it)."""
    config = ModelConfig.from_json({k: cfg[k] for k in ModelConfig.__dataclass_fields__ if k in cfg})
    trains = INPUTS[config.model].trains
    if trains is None:
        return "frozen", None, True
    encoder = getattr(config, trains)
    return finetune_mode(encoder), encoder.lora, False


def _check_finetune(cfg: dict[str, Any], where: str, finetune: str | None, lora: LoraSettings | None) -> None:
    """UserError unless the checkpoint's encoder trained as --finetune (and --lora-*) say; a joint model's encoders
    are its frozen parts'."""
    mode, theirs, _ = checkpoint_finetune(cfg)
    if finetune is not None and mode != finetune:
        raise UserError(f"{where}: checkpoint's encoder trained {mode}, not {finetune} (--finetune)")
    if lora is not None and theirs is not None and (
            (lora.rank, lora.alpha) != (theirs.rank, theirs.alpha) or (lora.targets and lora.targets != theirs.targets)):
        raise UserError(f"{where}: checkpoint's LoRA adapters have rank {theirs.rank}, alpha {theirs.alpha:g}, targets "
                        f"{','.join(theirs.targets)}, not those of --lora-rank / --lora-alpha / --lora-targets")


def check_expectations(cfg: dict[str, Any], where: str, model: str | None = None,
                       trajectory_set: TrajectorySet | None = None, prompt: str | None = None,
                       image_model: str | None = None, text_model: str | None = None, decoder: str | None = None,
                       mtp_modes: int | None = None, finetune: str | None = None,
                       lora: LoraSettings | None = None) -> None:
    """UserError naming the first mismatch between a checkpoint config and what the caller needs."""
    if model is not None and cfg["model"] != model:
        raise UserError(f"{where}: checkpoint is a {cfg['model']!r} model, not {model!r}")
    if finetune is not None or lora is not None:
        _check_finetune(cfg, where, finetune, lora)
    if decoder is not None and decoder_of(cfg) != decoder:
        raise UserError(f"{where}: checkpoint has the {decoder_of(cfg)} decoder, not {decoder}")
    if mtp_modes is not None and (decoder_of(cfg) != "mtp" or cfg["num_modes"] != mtp_modes):
        raise UserError(f"{where}: checkpoint has the {decoder_of(cfg)} decoder with {cfg['num_modes']} modes, "
                        f"not mtp with {mtp_modes}")
    if trajectory_set is not None and decoder_of(cfg) == "mtp":
        raise UserError(f"{where}: checkpoint has the mtp decoder, which regresses its {cfg['num_modes']} "
                        "trajectories and has no trajectory set; leave out --modes and --trajectory-set")
    if trajectory_set is not None and cfg["trajectory_set_sha"] != trajectory_set.sha:
        raise UserError(f"{where}: checkpoint was trained for trajectory set {trajectory_set_label(cfg)} "
                        f"({cfg['num_modes']} modes, hash {cfg['trajectory_set_sha']}), not the requested "
                        f"{trajectory_set.label} ({len(trajectory_set)} modes, hash {trajectory_set.sha})")
    text = cfg.get("text") or {}
    if prompt is not None and text.get("prompt") != prompt:
        raise UserError(f"{where}: checkpoint uses {text.get('prompt') or 'no'} prompts, not {prompt!r} prompts")
    image = cfg.get("image") or {}
    if image_model is not None and image.get("model") != image_model:
        raise UserError(f"{where}: checkpoint's image encoder is {image.get('model')!r}, not {image_model!r}")
    if text_model is not None and text.get("model") != text_model:
        raise UserError(f"{where}: checkpoint's text encoder is {text.get('model')!r}, not {text_model!r}")


def build_model(cfg: dict[str, Any] | ModelConfig, weights: dict[str, torch.Tensor], where: str = "checkpoint") -> CoverNetModel:
    """Rebuild a CoverNetModel from a config and its trained tensors; checks pre-trained digests and tensor names."""
    config = cfg if isinstance(cfg, ModelConfig) else ModelConfig.from_json({k: cfg[k] for k in ModelConfig.__dataclass_fields__ if k in cfg})
    if config.decoder == "covernet" and "trajectory_set" not in weights:
        raise UserError(f"{where}: the weights hold no trajectory_set")
    model = CoverNetModel(config, weights["trajectory_set"].numpy() if config.decoder == "covernet" else None)
    if not isinstance(cfg, ModelConfig):
        for part, rec in (cfg.get("pretrained") or {}).items():
            now = _pretrained_record(model).get(part)
            if now != rec:
                raise UserError(f"{where}: the {part} encoder was trained from pre-trained weights {rec}, "
                                f"but {now} is installed here; the checkpoint cannot be rebuilt")
    missing, unexpected = model.load_state_dict(weights, strict=False)
    missing = [k for k in missing if not model.is_pretrained(k)]
    if missing or unexpected:
        raise UserError(f"{where}: weights do not fit the {config.model} model of its config "
                        f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    return model


def load_model(folder: str | Path, device: str = "cpu", **expect) -> tuple[CoverNetModel, dict[str, Any]]:
    """(model in eval mode on `device`, config dict) of a checkpoint folder; `expect` as in check_expectations."""
    folder = Path(folder)
    cfg = read_config(folder)
    check_expectations(cfg, str(folder), **expect)
    try:
        weights = load_file(str(folder / "model.safetensors"))
    except (SafetensorError, OSError) as exc:  # a truncated, empty or foreign file
        raise damaged(folder, f"model.safetensors is unreadable ({exc})") from exc
    bad = [k for k, v in weights.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise damaged(folder, f"model.safetensors holds NaN or inf in {', '.join(bad[:3])}")
    try:
        model = build_model(cfg, weights, str(folder))
    except (TypeError, ValueError, KeyError) as exc:
        raise damaged(folder, f"its config does not describe a model ({type(exc).__name__}: {exc})") from exc
    if model.trajectory_set is not None and TrajectorySet(model.trajectory_set.numpy()).sha != cfg["trajectory_set_sha"]:
        raise damaged(folder, "the stored trajectory set does not match the hash in its config")
    return model.to(device).eval(), cfg


# --- the Predictor ----------------------------------------------------------------------------------


class CoverNetPredictor(Predictor):
    """A trained model as a Predictor: its K modes with their softmax probabilities (every set trajectory for the
    covernet decoder, the M regressed trajectories of each scene for mtp).

    trajectory_set: (K, 12, 2) [m] agent frame, None for mtp; decoder: "covernet" or "mtp";
    config: the checkpoint's config dict.
    Frozen stages are looked up in the content-keyed feature cache (predictors.cache).
    """

    def __init__(self, model: CoverNetModel, config: dict[str, Any], device: str = "cpu", batch_size: int = 64,
                 use_cache: bool = True, checkpoint: Path | None = None) -> None:
        self.model = model.to(device).eval()
        self.config = config
        self.name = config["model"]
        self.device = device
        self.batch_size = batch_size
        self.use_cache = use_cache
        self.checkpoint = checkpoint
        self.decoder = decoder_of(config)
        self.trajectory_set = (None if model.trajectory_set is None
                               else model.trajectory_set.cpu().numpy().astype(np.float64))
        self.trajectory_set_label = trajectory_set_label(config)
        self.uses_image = model.inputs.reads_image
        self.uses_text = model.inputs.reads_text
        self.prompt = (config.get("text") or {}).get("prompt")  # a predictors.encoders.PROMPT_TYPES or None
        speeds = (config.get("data") or {}).get("future_speed_mps_p1_p99")
        self.training_speed_range_mps = tuple(speeds) if speeds else None

    def predict(self, scenes: Sequence[Scene]) -> list[Prediction]:
        scenes = list(scenes)
        out: list[Prediction] = []
        for s in range(0, len(scenes), self.batch_size):
            trajectories, probs = self.modes(scenes[s:s + self.batch_size])
            out.extend(Prediction(t, p) for t, p in zip(trajectories, probs))
        return out

    def modes(self, scenes: Sequence[Scene]) -> tuple[np.ndarray, np.ndarray]:
        """(B, K, 12, 2) [m] agent frame trajectories and (B, K) their softmax probabilities."""
        with torch.inference_mode():
            feats = self.model.frozen_features(scenes, use_cache=self.use_cache)
            output, _ = self.model(feats, state_tensor(scenes))
            trajectories, logits = self.model.modes(output)
            p = torch.softmax(logits.double(), dim=-1).cpu().numpy()
        if self.trajectory_set is not None:  # the set itself, in float64, for every scene
            trajectories = np.broadcast_to(self.trajectory_set, (len(p), *self.trajectory_set.shape))
        else:
            trajectories = trajectories.double().cpu().numpy()
        return trajectories, p / p.sum(1, keepdims=True)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters())


def load_checkpoint(path: str | Path, device: str = "cpu", batch_size: int = 64, use_cache: bool = True, **expect) -> CoverNetPredictor:
    """A checkpoint folder -> CoverNetPredictor; `expect` (model=, trajectory_set=, prompt=, ...) must match."""
    model, cfg = load_model(path, device, **expect)
    return CoverNetPredictor(model, cfg, device, batch_size, use_cache, Path(path))
