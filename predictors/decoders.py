"""The decoders that turn a head's output into trajectories with probabilities, and the loss each trains with.

Two decoders (`DECODERS`, chosen by `ModelConfig.decoder`, `simeval train --decoder`), both fed by either head of
predictors.covernet (`covernet` or `linear`), which only sizes its last layer by `Decoder.output_width`:
- `covernet`: the K outputs are logits over a fixed trajectory set (CoverNet, Phan-Minh et al.); loss
  `predictors.covernet.covernet_loss`.
- `mtp`: Multiple-Trajectory Prediction (Cui et al.) as nuscenes-devkit `prediction/models/mtp.py` lays out its
  output: M regressed trajectories (M * 12 * 2 values, agent frame [m]) followed by M mode logits. The loss is
  the devkit's own `MTPLoss` (called, not copied): the mode whose end point lies within 5 degrees of the ground
  truth's and is closest by mean L2 is regressed (smooth L1) and classified (cross-entropy). The model has no
  trajectory set.
The devkit's mtp.py imports its CNN backbones from torchvision, which MTPLoss does not use and which cannot be
installed beside every torch build: without torchvision, `devkit_mtp_loss` executes the MTPLoss class alone from
the installed devkit's source file. MTPLoss picks a random mode (Python's `random`) when no mode is within its angle; `seeded_python_random` makes
that draw a function of the training seed and epoch, so training stays reproducible and resumable.
"""
from __future__ import annotations

import ast
import contextlib
import functools
import importlib.util
import math
import random
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Iterator, List, Tuple

import torch
from torch.nn import functional as F

from predictors.covernet import covernet_loss
from predictors.kinds import DECODER_NAMES
from simeval.scene import FUTURE_STEPS


class Decoder(ABC):
    """How a (B, W) head output is read as K modes, and the loss that trains it."""

    name: str = ""

    @abstractmethod
    def output_width(self, num_modes: int) -> int:
        """W: how many outputs the head gives for `num_modes` modes."""

    @abstractmethod
    def loss(self, output: torch.Tensor, targets: torch.Tensor, trajectory_set: torch.Tensor | None) -> torch.Tensor:
        """Mean loss of (B, W) outputs against (B, 12, 2) [m] futures."""

    @abstractmethod
    def modes(self, output: torch.Tensor, trajectory_set: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, W) outputs -> trajectories (B, K, 12, 2) [m] agent frame and logits (B, K)."""


class CoverNetDecoder(Decoder):
    """Logits over the fixed trajectory set (K, 12, 2)."""

    name = "covernet"

    def output_width(self, num_modes: int) -> int:
        return num_modes

    def loss(self, output, targets, trajectory_set):
        return covernet_loss(output, targets, trajectory_set)

    def modes(self, output, trajectory_set):
        return trajectory_set[None].expand(len(output), *trajectory_set.shape), output  # (B, K, 12, 2), (B, K)


class MTPDecoder(Decoder):
    """M regressed trajectories and their logits, in the devkit MTP's output layout, trained by its MTPLoss."""

    name = "mtp"

    def output_width(self, num_modes: int) -> int:
        return num_modes * FUTURE_STEPS * 2 + num_modes  # the devkit MTP's fc2 width

    def loss(self, output, targets, trajectory_set):
        num_modes = output.shape[1] // (FUTURE_STEPS * 2 + 1)
        # the devkit's defaults (regression weight 1, angle threshold 5 degrees), as its run_mtp.py uses them;
        # its targets are (B, 1, T, 2); float32, as autocast may hand a bf16 output
        return devkit_mtp_loss()(num_modes)(output.float(), targets[:, None].float())

    def modes(self, output, trajectory_set):
        num_modes = output.shape[1] // (FUTURE_STEPS * 2 + 1)
        trajectories = output[:, :-num_modes].reshape(len(output), num_modes, FUTURE_STEPS, 2)  # (B, M, 12, 2)
        return trajectories, output[:, -num_modes:]  # (B, M, 12, 2), (B, M)


DECODERS: dict[str, Decoder] = {d.name: d for d in (CoverNetDecoder(), MTPDecoder())}
assert tuple(DECODERS) == DECODER_NAMES, "predictors.kinds.DECODER_NAMES lists the decoders for the CLI"


@contextlib.contextmanager
def seeded_python_random(seed: int) -> Iterator[None]:
    """Python's global `random` seeded with `seed` inside, restored after (MTPLoss draws from it)."""
    state = random.getstate()
    random.seed(seed)
    try:
        yield
    finally:
        random.setstate(state)


@functools.cache
def devkit_mtp_loss() -> type:
    """The nuscenes-devkit's `MTPLoss` class: imported, or without torchvision executed alone from the installed
    `nuscenes/prediction/models/mtp.py` with the names that module gives it (its draws use the global `random`)."""
    try:
        from nuscenes.prediction.models.mtp import MTPLoss
    except ModuleNotFoundError as exc:
        if exc.name is None or not exc.name.startswith("torchvision"):
            raise
    else:
        return MTPLoss
    spec = importlib.util.find_spec("nuscenes.prediction.models")
    path = Path(spec.submodule_search_locations[0], "mtp.py")
    tree = ast.parse(path.read_text())
    body = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "MTPLoss"]
    namespace = {"math": math, "random": random, "torch": torch, "nn": torch.nn, "f": F, "List": List, "Tuple": Tuple,
                 "__name__": "nuscenes.prediction.models.mtp"}
    exec(compile(ast.Module(body=body, type_ignores=[]), str(path), "exec"), namespace)
    return namespace["MTPLoss"]
