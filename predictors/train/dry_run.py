"""The dry run of `simeval train --dry-run`: the model a profile would train, built without weights or data, to count
its parameters."""
from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
import torch

from predictors.decoders import DECODERS
from predictors.encoders import LoraSettings, finetune_mode
from predictors.inputs import INPUTS
from predictors.kinds import KINDS
from predictors.models import CoverNetModel
from predictors.train.profiles import get_profile, head_of, model_config
from simeval.errors import UserError


def architecture(model: str, num_modes: int, profile: str = "default", head: str | None = None,
                 image_model: str | None = None, text_model: str | None = None, decoder: str = "covernet",
                 finetune: str | None = None, lora: LoraSettings | None = None) -> dict[str, Any]:
    """What `train` would build for `model`, built from the encoders' published configurations on the meta device
    (no weights, no data, no hub, nothing allocated) with the head sized for `num_modes` modes of `decoder`: the
    model's settings and its parameter counts (CoverNetModel.parameter_counts). A joint model's encoders are the
    profile's, frozen, as its trained parts would give them. With `finetune` "lora" peft adds the adapters on the
    meta device too, so "trainable" counts them and the head (nothing else requires gradients)."""
    if model not in KINDS:
        raise UserError(f"cannot train {model!r}; trainable models: {', '.join(KINDS)}")
    if num_modes < 1:
        raise UserError(f"--modes {num_modes}: must be at least 1")
    prof = get_profile(profile)
    if decoder not in DECODERS:
        raise UserError(f"unknown decoder {decoder!r}; known: {', '.join(DECODERS)}")
    cfg = model_config(model, prof, head_of(prof, head), num_modes, trajectory_set_sha="", epsilon_m=None,
                       fingerprint="", image_model=image_model, text_model=text_model, decoder=decoder,
                       finetune=finetune, lora=lora)
    tset = np.zeros((num_modes, 12, 2), dtype=np.float32) if decoder == "covernet" else None
    with torch.device("meta"):
        net = CoverNetModel(cfg, tset, pretrained=False)
    trains = INPUTS[model].trains  # the encoder that trains (joint: neither, see above)
    encoder = getattr(cfg, trains) if trains is not None else None
    return {"model": model, "profile": profile, "head": cfg.head.kind, "decoder": decoder, "num_modes": num_modes,
            "image_encoder": cfg.image and cfg.image.model, "text_encoder": cfg.text and cfg.text.model,
            "finetune": finetune_mode(encoder) if encoder is not None else "frozen",
            "lora": asdict(encoder.lora) if encoder is not None and encoder.lora is not None else None,
            **net.parameter_counts()}
