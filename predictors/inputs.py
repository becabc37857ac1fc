"""What each trainable model kind reads and how: its input (raster, prompt or both), its features and their cache key.

One object per kind, registered by its name (`register`; `INPUTS` lists them); `CoverNetModel` (predictors.models) and the
training (predictors.train) ask it instead of branching on the kind:

- `ImageInput`: the raster (simeval.representations.rasterize) through the image encoder;
- `TextInput`: a prompt (`PROMPTS`: Bézier lanes, discretized lanes, Bézier lanes with the nearest other agents)
  through the text encoder;
- `JointInput`: both through the two frozen encoders of its trained parts, their embeddings concatenated and
  blended by a dense layer (the joint classifier's).

A kind's *features* are what `CoverNetModel.forward` takes per sample: its encoders' frozen stage applied
(predictors.encoders). Where that stage is frozen they are looked up in the content-keyed feature cache
(predictors.cache) under the stage's identity (`cache_key`) and the input: the prompt's text, or the Scene's digest
with the code that draws it (`inputs_code_digest`).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable, ClassVar, Sequence

import torch
from torch import nn

from predictors.cache import digest, feature_cache, inputs_code_digest, scene_digest
from predictors.covernet import ClassifierLayout
from predictors.encoders import PROMPT_TYPES, ImageEncoder, TextEncoder, module_digest
from predictors.kinds import AGENTS_KINDS, AGENTS_PROMPT_NEIGHBOURS, JOINT_TEXT_PART, KINDS, PROMPT_OF_KIND
from simeval.scene import Scene


# --- prompts ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Prompt:
    """A prompt type: the simeval.representations function that writes a Scene's text, and its options."""

    name: str  # predictors.encoders.PROMPT_TYPES
    writer: str  # simeval.representations.<writer>(scene, ...) -> str
    neighbours: int | None = None  # [agents] the nearest other agents bezier_prompt lists (None: its default, none)

    def function(self) -> Callable[[Scene], str]:
        from simeval import representations  # drawing code: imported when a prompt is written, not with the models

        write = getattr(representations, self.writer)
        return write if self.neighbours is None else partial(write, neighbours=self.neighbours)


PROMPTS: dict[str, Prompt] = {p.name: p for p in (
    Prompt("bezier", "bezier_prompt"),
    Prompt("discretized", "discretized_prompt"),
    Prompt("bezier-agents", "bezier_prompt", neighbours=AGENTS_PROMPT_NEIGHBOURS),
)}
assert tuple(PROMPTS) == PROMPT_TYPES, "predictors.encoders.PROMPT_TYPES lists the prompt types for the configs"


def prompt_function(prompt: str) -> Callable[[Scene], str]:
    """Scene -> the text of a `prompt` type (predictors.encoders.PROMPT_TYPES), what a text encoder of it reads."""
    return PROMPTS[prompt].function()


# --- features of one encoder ---------------------------------------------------------------------------


def raster_features(encoder: ImageEncoder, scenes: Sequence[Scene], use_cache: bool,
                    cache_root: Path | None, digests: Sequence[str] | None = None) -> list[torch.Tensor]:
    """The image encoder's frozen stage on each Scene's raster, cached per (stage, Scene, drawing code) when frozen.
    digests: the scenes' `scene_digest`s, when the caller has them."""
    from simeval.representations import rasterize

    ident = encoder.cache_identity if use_cache else None
    if ident is None:
        return encoder.frozen_features([rasterize(s) for s in scenes])
    digests = [scene_digest(s) for s in scenes] if digests is None else digests
    keys = [digest(ident, d, inputs_code_digest()) for d in digests]
    return feature_cache(ident, cache_root).fetch(keys, lambda idx: encoder.frozen_features([rasterize(scenes[i]) for i in idx]))


# prompts written in this process, by (prompt type, scene_digest): the joint model's training reads the prompts of the
# scenes its text part's training wrote moments before (2,500 Bézier fits, ~12 s of the README's first command)
_WRITTEN: dict[tuple[str, str], str] = {}
MAX_WRITTEN = 50_000  # prompts kept (~2 kB each) before the memo starts over


def scene_prompts(prompt: str, scenes: Sequence[Scene], digests: Sequence[str] | None = None) -> list[str]:
    """The text of prompt type `prompt` for each Scene, each Scene's content written once per process (the
    code that writes it does not change within one). digests: the scenes' `scene_digest`s, when the caller has them."""
    write = prompt_function(prompt)
    digests = [scene_digest(s) for s in scenes] if digests is None else digests
    out = []
    for scene, d in zip(scenes, digests):
        text = _WRITTEN.get((prompt, d))
        if text is None:
            if len(_WRITTEN) >= MAX_WRITTEN:
                _WRITTEN.clear()
            text = _WRITTEN[prompt, d] = write(scene)
        out.append(text)
    return out


def prompt_features(encoder: TextEncoder, prompts: Sequence[str], use_cache: bool,
                    cache_root: Path | None) -> list[torch.Tensor]:
    """The text encoder's frozen stage on each prompt, cached per (stage, prompt text) when frozen."""
    ident = encoder.cache_identity if use_cache else None
    if ident is None:
        return encoder.frozen_features(prompts)
    keys = [digest(ident, p) for p in prompts]
    return feature_cache(ident, cache_root).fetch(keys, lambda idx: encoder.frozen_features([prompts[i] for i in idx]))


# --- one object per kind ----------------------------------------------------------------------------


# the code that makes each input (the prompts' Bézier fit is simeval.geometry's): a change retrains (its digest is
# part of the default checkpoint folder's name, predictors.train.checkpoints)
RASTER_CODE = ("simeval.representations.raster",)
PROMPT_CODE = ("simeval.representations.prompts", "simeval.geometry")


class ModelInput(ABC):
    """What a model kind reads (`reads_image`, `reads_text`, `prompt`), how its scenes become features, and what of
    it trains. `model` in the methods is the CoverNetModel (predictors.models) the kind is the config's kind of."""

    kind: str  # predictors.kinds.KINDS
    prompt: str | None  # the prompt type its text encoder reads (predictors.encoders.PROMPT_TYPES); None: no text
    train_as: str  # the profile's TrainConfig it takes (a *-agents kind trains as the kind it extends)
    parts: dict[str, str]  # {"image": kind, "text": kind}: the trained models whose encoders it freezes; {} for none
    reads_image: ClassVar[bool]
    reads_text: ClassVar[bool]
    blends: ClassVar[bool] = False  # True: a dense layer blends two frozen embeddings (ModelConfig.blend_dim)
    # the encoder config --finetune trains ("image" or "text": a ModelConfig / Profile field); None: nothing, the
    # joint kinds freeze their trained parts' encoders
    trains: ClassVar[str | None]
    code_modules: ClassVar[tuple[str, ...]]  # RASTER_CODE and / or PROMPT_CODE

    @property
    def profile_kinds(self) -> tuple[str, ...]:
        """The profile's TrainConfig entries that shape a model of this kind (joint: its parts' too)."""
        return (self.train_as,)

    def build(self, model: Any) -> tuple[nn.Module | None, int, ClassifierLayout]:
        """What lies between the encoders and the head: (the blend layer or None, the head's input width, the
        classifier layout the linear head follows)."""
        encoder = model.image if self.reads_image else model.text
        return None, encoder.dim, encoder.classifier_layout

    def frozen_modules(self, model: Any) -> list[nn.Module]:
        """The modules that stay in eval mode while the model trains (beyond each encoder's own frozen layers)."""
        return []

    def cache_key(self, model: Any) -> str | None:
        """The identity of the frozen stage in the feature cache (None when that stage is not worth caching)."""
        return (model.image if self.reads_image else model.text).cache_identity

    @abstractmethod
    def features(self, model: Any, scenes: Sequence[Scene], use_cache: bool = True,
                 cache_root: Path | None = None) -> list[torch.Tensor]:
        """Per-sample frozen-stage tensors of `scenes` (the raster / prompt drawn here)."""

    def embed(self, model: Any, features: Sequence[torch.Tensor]) -> torch.Tensor:
        """A batch of features -> (B, D) embeddings fed to the head."""
        return (model.image if self.reads_image else model.text).embed_features(features)


@dataclass(frozen=True)
class ImageInput(ModelInput):
    """The raster through the image encoder."""

    kind: str
    prompt: None = None
    train_as: str = "image"
    parts: dict[str, str] = field(default_factory=dict)
    reads_image: ClassVar[bool] = True
    reads_text: ClassVar[bool] = False
    trains: ClassVar[str | None] = "image"
    code_modules: ClassVar[tuple[str, ...]] = RASTER_CODE

    def features(self, model: Any, scenes: Sequence[Scene], use_cache: bool = True,
                 cache_root: Path | None = None) -> list[torch.Tensor]:
        return raster_features(model.image, scenes, use_cache, cache_root)  # the encoder caches its frozen layers


@dataclass(frozen=True)
class TextInput(ModelInput):
    """A prompt of type `prompt` through the text encoder."""

    kind: str
    prompt: str
    train_as: str
    parts: dict[str, str] = field(default_factory=dict)
    reads_image: ClassVar[bool] = False
    reads_text: ClassVar[bool] = True
    trains: ClassVar[str | None] = "text"
    code_modules: ClassVar[tuple[str, ...]] = PROMPT_CODE

    def features(self, model: Any, scenes: Sequence[Scene], use_cache: bool = True,
                 cache_root: Path | None = None) -> list[torch.Tensor]:
        return prompt_features(model.text, scene_prompts(self.prompt, scenes), use_cache, cache_root)


@dataclass(frozen=True)
class JointInput(ModelInput):
    """The raster and a prompt through the frozen encoders of its trained image and text models (`parts`); the
    features are their embeddings concatenated (cached as one value per Scene)."""

    kind: str
    prompt: str
    train_as: str
    parts: dict[str, str]  # {"image": "image", "text": its text kind (predictors.kinds.JOINT_TEXT_PART)}
    reads_image: ClassVar[bool] = True
    reads_text: ClassVar[bool] = True
    blends: ClassVar[bool] = True
    trains: ClassVar[str | None] = None
    code_modules: ClassVar[tuple[str, ...]] = RASTER_CODE + PROMPT_CODE

    @property
    def profile_kinds(self) -> tuple[str, ...]:
        return ("image", "text", self.train_as)

    def build(self, model: Any) -> tuple[nn.Module | None, int, ClassifierLayout]:
        model.image.requires_grad_(False)
        model.text.requires_grad_(False)
        blend = nn.Sequential(nn.Linear(model.image.dim + model.text.dim, model.config.blend_dim), nn.ReLU())
        # the blend layer is the joint classifier's dense layer: a linear head adds only the last one
        return blend, model.config.blend_dim, ClassifierLayout()

    def frozen_modules(self, model: Any) -> list[nn.Module]:
        return [model.image, model.text]  # the fine-tuned encoders stay frozen, in eval mode

    def cache_key(self, model: Any) -> str | None:
        return f"joint|{module_digest(model.image)}|{module_digest(model.text)}|{model.config.text.prompt}"

    def features(self, model: Any, scenes: Sequence[Scene], use_cache: bool = True,
                 cache_root: Path | None = None) -> list[torch.Tensor]:
        ident = model.frozen_identity() if use_cache else None
        if ident is None:
            return self._embeddings(model, scenes, use_cache, cache_root)
        digests = [scene_digest(s) for s in scenes]
        keys = [digest(ident, d, inputs_code_digest()) for d in digests]
        return feature_cache(ident, cache_root).fetch(
            keys, lambda idx: self._embeddings(model, [scenes[i] for i in idx], use_cache, cache_root,
                                               [digests[i] for i in idx]))

    def _embeddings(self, model: Any, scenes: Sequence[Scene], use_cache: bool,
                    cache_root: Path | None, digests: Sequence[str] | None = None) -> list[torch.Tensor]:
        digests = [scene_digest(s) for s in scenes] if digests is None else digests
        img_feats = raster_features(model.image, scenes, use_cache, cache_root, digests)
        txt_feats = prompt_features(model.text, scene_prompts(self.prompt, scenes, digests), use_cache, cache_root)
        out = []
        with torch.inference_mode():
            for s in range(0, len(scenes), 64):
                e_img = model.image.embed_features(img_feats[s:s + 64]).float().cpu()  # (b, D_image)
                e_txt = model.text.embed_features(txt_feats[s:s + 64]).float().cpu()  # (b, D_text)
                out.extend(torch.cat([e_img, e_txt], dim=1).clone())
        return out

    def embed(self, model: Any, features: Sequence[torch.Tensor]) -> torch.Tensor:
        return model.blend(torch.stack(list(features)).to(model.blend[0].weight.device).float())  # (B, blend_dim)


# --- the registry -------------------------------------------------------------------------------------


INPUTS: dict[str, ModelInput] = {}


def register(inputs: ModelInput) -> ModelInput:
    """Add a kind's input object under its kind name; a name registered twice raises."""
    if inputs.kind in INPUTS:
        raise ValueError(f"predictors.inputs: kind {inputs.kind!r} is registered already")
    INPUTS[inputs.kind] = inputs
    return inputs


register(ImageInput("image"))
register(TextInput("text", PROMPT_OF_KIND["text"], train_as="text"))
register(TextInput("text-discrete", PROMPT_OF_KIND["text-discrete"], train_as="text-discrete"))
register(JointInput("joint", PROMPT_OF_KIND["joint"], train_as="joint",
                    parts={"image": "image", "text": JOINT_TEXT_PART["joint"]}))
register(TextInput("text-agents", PROMPT_OF_KIND["text-agents"], train_as=AGENTS_KINDS["text-agents"]))
register(JointInput("joint-agents", PROMPT_OF_KIND["joint-agents"], train_as=AGENTS_KINDS["joint-agents"],
                    parts={"image": "image", "text": JOINT_TEXT_PART["joint-agents"]}))
assert tuple(INPUTS) == KINDS, "predictors.kinds.KINDS lists the registered kinds for the CLI, in this order"
