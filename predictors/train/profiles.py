"""Training profiles and what they make of `simeval train`'s options: the optimisation settings, the model config,
the decoder's outputs and the fine-tuning of an encoder.

`paper` follows the paper: BEiT-B and DistilBERT fully fine-tuned on the whole training split (GPU), each under its
Hugging Face classifier head (`linear`; `--head covernet` with ResNet-50 gives the CoverNet rows of Table I).
`default` is sized for the README's first command on a 2-core CPU (image + text + joint in at most ~6 minutes): the
text encoder (offline all-MiniLM-L6-v2) is frozen and its CLS embeddings cached; the image encoder (ImageNet
EfficientNet-Lite0 on the raster resized to `image_size`) keeps its first blocks frozen and cached and fine-tunes the
rest; each model trains on a seeded subset of the training split; joint trains only its blend layer and head on the
cached frozen embeddings. See the README for the measured time and accuracy cost.

`--finetune frozen|full|lora` trains the model's encoder otherwise than its profile does: frozen (cached
embeddings), full, or LoRA adapters through peft on the frozen weights (`LoraSettings`; like full fine-tuning the
encoder then runs at every step, with no feature cache, but only the adapters and the head train and are stored).
Where the profile keeps that encoder frozen (the default profile's text models), full and lora are a
`FinetuneStage`: a short second stage that starts from the frozen model's checkpoint. Which encoder a kind trains,
and what it reads, is its input object's (predictors.inputs).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from predictors.covernet import HEADS, HeadConfig
from predictors.decoders import DECODERS
from predictors.encoders import (LITE0, ImageEncoderConfig, LoraSettings, TextEncoderConfig, architecture_config,
                                 finetune_mode, lora_targets)
from predictors.inputs import INPUTS
from predictors.kinds import FINETUNE_MODES, MTP_MODES, PROFILE_NAMES
from predictors.models import ModelConfig
from predictors.trajectory_sets import TrajectorySet, select_trajectory_set
from simeval.errors import UserError
from simeval.source import SceneSource


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of one model."""

    epochs: int = 10  # passes over the (sub-sampled) training split
    batch_size: int = 64  # samples per step
    lr: float = 1e-3  # AdamW learning rate
    weight_decay: float = 1e-4  # AdamW weight decay
    max_train: int | None = None  # training samples used, a seeded subset (None = the whole split)
    max_val: int | None = None  # selection (validation) samples used, a seeded subset (None = the whole split)


@dataclass(frozen=True)
class FinetuneStage:
    """How `--finetune full|lora` trains a kind whose encoder its profile keeps frozen: as a second stage, from the
    profile's own (frozen-encoder) checkpoint of the kind, whose head it starts with; LoRA's adapters start at
    zero, so that stage starts at the frozen model exactly (linear probing, then fine-tuning: Kumar et al. 2022,
    "Fine-tuning can distort pretrained features"). The frozen stage saw its samples for many epochs on cached
    embeddings; an encoder that runs at every step affords a pass or two on the default profile's CPU budget."""

    train: TrainConfig
    dropout: float | None = 0.0  # TextEncoderConfig.dropout of the trained text encoder: as the frozen one computed


@dataclass(frozen=True)
class Profile:
    """A named set of encoder, head and optimisation settings."""

    name: str
    image: ImageEncoderConfig
    text: TextEncoderConfig
    head: HeadConfig  # its kind is the default of --head
    blend_dim: int  # joint: width of the dense layer blending the frozen embeddings
    train: dict[str, TrainConfig] = field(default_factory=dict)  # per model kind
    finetune: dict[str, FinetuneStage] = field(default_factory=dict)  # per --finetune mode, see FinetuneStage


PROFILES: dict[str, Profile] = {
    # 2-core CPU, ~6 minutes for image + text + joint on the embedded data (see the README for the cost)
    "default": Profile(
        name="default",
        image=ImageEncoderConfig(model="efficientnet-lite0", image_size=128, frozen_blocks=15),
        text=TextEncoderConfig(model="all-MiniLM-L6-v2", max_length=512, frozen=True),
        # covernet: on train_val it beat linear by far for text (the frozen MiniLM's CLS embedding carries little
        # of the prompt's speed, which this head is given as the state) and lost little for image (README,
        # benchmarks/training.py --head)
        head=HeadConfig(kind="covernet", hidden=(512,), dropout=0.1),
        blend_dim=512,
        train={
            "image": TrainConfig(epochs=8, batch_size=64, lr=1e-3, max_train=2000, max_val=500),
            "text": TrainConfig(epochs=30, batch_size=64, lr=1e-3, max_train=2000, max_val=500),
            "text-discrete": TrainConfig(epochs=30, batch_size=64, lr=1e-3, max_train=2000, max_val=500),
            "joint": TrainConfig(epochs=30, batch_size=64, lr=1e-4, max_train=2000, max_val=500),
        },
        # one pass over the frozen model's 2,000 samples (the same seeded subset): ~7 minutes on 2 cores (README);
        # the adapters take a LoRA learning rate, the full encoder one of BERT fine-tuning (its head starts trained)
        finetune={
            "lora": FinetuneStage(TrainConfig(epochs=1, batch_size=16, lr=5e-4, max_train=2000, max_val=500)),
            "full": FinetuneStage(TrainConfig(epochs=1, batch_size=16, lr=5e-5, max_train=2000, max_val=500)),
        },
    ),
    # the paper's encoders, fully fine-tuned on the whole split; meant for a GPU
    "paper": Profile(
        name="paper",
        image=ImageEncoderConfig(model="microsoft/beit-base-patch16-224-pt22k-ft22k", image_size=224, frozen_blocks=0),
        text=TextEncoderConfig(model="distilbert-base-uncased", max_length=512, frozen=False),
        # the Hugging Face classifiers of the paper; with --head covernet the devkit head (4096 hidden)
        head=HeadConfig(kind="linear", hidden=(4096,), dropout=0.0),
        blend_dim=4096,  # the joint classifier: concatenated embeddings -> 4096 -> K
        train={
            "image": TrainConfig(epochs=20, batch_size=16, lr=2e-5),
            "text": TrainConfig(epochs=20, batch_size=16, lr=2e-5),
            "text-discrete": TrainConfig(epochs=20, batch_size=16, lr=2e-5),
            "joint": TrainConfig(epochs=20, batch_size=64, lr=1e-3),
        },
    ),
}


assert tuple(PROFILES) == PROFILE_NAMES, "predictors.kinds.PROFILE_NAMES lists the profiles for the CLI"


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise UserError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return PROFILES[name]


def head_of(profile: Profile, head: str | None) -> HeadConfig:
    """The profile's head, of kind `head` when one is given (--head)."""
    if head is None:
        return profile.head
    if head not in HEADS:
        raise UserError(f"unknown head {head!r}; known: {', '.join(HEADS)}")
    return replace(profile.head, kind=head)


@dataclass(frozen=True)
class DecoderModes:
    """What a decoder predicts over: the trajectory set (covernet) or none (mtp), and how many modes."""

    decoder: str  # predictors.decoders.DECODERS
    trajectory_set: TrajectorySet | None  # covernet: the set the head classifies over; mtp: None
    num_modes: int  # K: the set's size, or MTP's M

    @property
    def key(self) -> str:
        """The part of the default checkpoint folder's name that tells the outputs apart: the set's hash, mtp<M>."""
        return self.trajectory_set.sha if self.trajectory_set is not None else f"{self.decoder}{self.num_modes}"


def decoder_modes(train_source: SceneSource | None, decoder: str | None = None, mtp_modes: int | None = None,
                  modes: int | None = None, epsilon: float | None = None,
                  trajectory_set: str | Path | None = None) -> DecoderModes:
    """The decoder's outputs: for covernet (default) the set `select_trajectory_set` gives for `modes` /
    `epsilon` / `trajectory_set`; for mtp `mtp_modes` trajectories (default MTP_MODES) and no set.
    UserError for a set option beside mtp, or `mtp_modes` beside covernet."""
    decoder = decoder or "covernet"
    if decoder not in DECODERS:
        raise UserError(f"unknown decoder {decoder!r}; known: {', '.join(DECODERS)}")
    if decoder == "covernet":
        if mtp_modes is not None:
            raise UserError(f"--mtp-modes {mtp_modes}: needs --decoder mtp (the covernet decoder's modes are its trajectory set)")
        tset = select_trajectory_set(train_source, modes, epsilon, trajectory_set)
        return DecoderModes(decoder, tset, len(tset))
    given = [name for name, v in (("--modes", modes), ("--epsilon", epsilon), ("--trajectory-set", trajectory_set))
             if v is not None]
    if given:
        raise UserError(f"{' and '.join(given)}: the mtp decoder regresses its trajectories and has no trajectory set "
                        "(its number of modes is --mtp-modes)")
    num_modes = MTP_MODES if mtp_modes is None else mtp_modes
    if num_modes < 1:
        raise UserError(f"--mtp-modes {num_modes}: must be at least 1")
    return DecoderModes(decoder, None, num_modes)


def finetune_stage(kind: str, profile: Profile, finetune: str | None) -> FinetuneStage | None:
    """The profile's FinetuneStage when `finetune` trains an encoder the profile keeps frozen for `kind`, else None
    (then the kind trains as the profile's `train` says, from scratch)."""
    stage = profile.finetune.get(finetune) if finetune is not None else None
    if stage is None:
        return None
    trains = INPUTS[kind].trains
    return stage if trains is not None and finetune_mode(getattr(profile, trains)) == "frozen" else None


def check_finetune(kind: str, finetune: str | None, lora: LoraSettings | None) -> None:
    """UserError for fine-tuning options no `kind` model takes (before any data or weights are read)."""
    if finetune is None:
        if lora is not None:
            raise UserError("--lora-rank, --lora-alpha and --lora-targets need --finetune lora")
        return
    if finetune not in FINETUNE_MODES:
        raise UserError(f"--finetune {finetune}: expected one of {', '.join(FINETUNE_MODES)}")
    if INPUTS[kind].trains is None:
        raise UserError(f"--finetune: {kind} trains its blend layer and head on its frozen, already trained parts; "
                        "train its image and text parts with --finetune instead")
    if finetune != "lora" and lora is not None:
        raise UserError(f"--lora-rank, --lora-alpha and --lora-targets need --finetune lora, not {finetune}")


def _finetuned(kind: str, profile: Profile, encoders: dict[str, ImageEncoderConfig | TextEncoderConfig],
               finetune: str | None, lora: LoraSettings | None) -> dict[str, ImageEncoderConfig | TextEncoderConfig]:
    """The encoder configs ({"image": ..., "text": ...}) with the encoder `kind` trains set as `finetune` says (None:
    as the profile has it); LoRA's targets are resolved for the encoder's architecture, so the checkpoint names them."""
    check_finetune(kind, finetune, lora)
    if finetune is None:
        return encoders
    trains = INPUTS[kind].trains
    encoder = encoders[trains]
    if finetune == "lora":
        if encoder.model == LITE0:
            raise UserError(f"--finetune lora: {LITE0} has no attention projections to adapt; use a transformers image "
                            "encoder (--image-encoder microsoft/beit-base-patch16-224-pt22k-ft22k) or --finetune full")
        lora = lora or LoraSettings()
        lora = replace(lora, targets=lora_targets(lora, architecture_config(encoder.model)))
    else:
        lora = None
    return {**encoders, trains: encoder.finetuned(finetune, lora, finetune_stage(kind, profile, finetune))}


def model_config(kind: str, profile: Profile, head: HeadConfig, num_modes: int, trajectory_set_sha: str,
                 epsilon_m: float | None, fingerprint: str, image_model: str | None, text_model: str | None,
                 decoder: str = "covernet", finetune: str | None = None, lora: LoraSettings | None = None) -> ModelConfig:
    """The ModelConfig a `kind` model of `profile` trains as, with the options of `simeval train` applied."""
    inputs = INPUTS[kind]
    image = profile.image
    if image_model:  # a transformers image model freezes all or nothing: a partly frozen one (default) is frozen
        partly = image_model != LITE0 and image.frozen_blocks > 0
        image = replace(image, model=image_model, frozen_blocks=-1 if partly else image.frozen_blocks)
    text = replace(profile.text, model=text_model) if text_model else profile.text
    text = replace(text, prompt=inputs.prompt or "bezier")
    encoders = _finetuned(kind, profile, {"image": image, "text": text}, finetune, lora)
    return ModelConfig(model=kind, num_modes=num_modes, trajectory_set_sha=trajectory_set_sha, epsilon_m=epsilon_m,
                       image=encoders["image"] if inputs.reads_image else None,
                       text=encoders["text"] if inputs.reads_text else None,
                       head=head, blend_dim=profile.blend_dim if inputs.blends else 0,
                       profile=profile.name, data_fingerprint=fingerprint, decoder=decoder)
