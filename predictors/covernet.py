"""The heads that give logits over a fixed trajectory set, and the CoverNet classification loss.

Two heads (`HEADS`, chosen by `HeadConfig.kind`, `simeval train --head`):
- `covernet`: as in nuscenes-devkit `prediction/models/covernet.py`, the agent state (speed, acceleration, yaw
  rate) is concatenated to the encoder embedding and a stack of dense layers maps it to one logit per set
  trajectory. Unlike the devkit, the final layer has no ReLU: logits must be able to go negative for a softmax
  to express "unlikely".
- `linear`: the classifier head Hugging Face puts on the encoder (`...ForImageClassification`,
  `...ForSequenceClassification`), as the paper fine-tunes those classifiers: fed by the embedding alone.
The loss is cross-entropy to the set trajectory closest to the ground truth by mean pointwise L2 distance (the
devkit's `ConstantLatticeLoss`), computed for the whole batch at once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn
from torch.nn import functional as F

from predictors.kinds import HEAD_NAMES

ASV_DIM = 3  # agent state vector: speed [m/s], acceleration [m/s^2], yaw rate [rad/s]


@dataclass(frozen=True)
class HeadConfig:
    """Which head maps the encoder embedding to logits, and the layers of the covernet head."""

    hidden: tuple[int, ...] = (4096,)  # covernet: hidden layer widths; the devkit's CoverNet default is [4096]
    dropout: float = 0.0  # covernet: dropout before each hidden layer (0 = none, as in the devkit)
    kind: str = "covernet"  # "linear" or "covernet" (checkpoints written before heads had kinds are covernet)

    def __post_init__(self) -> None:
        if self.kind not in HEAD_NAMES:
            raise ValueError(f"HeadConfig.kind: expected one of {HEAD_NAMES}, got {self.kind!r}")


@dataclass(frozen=True)
class ClassifierLayout:
    """The layers of a Hugging Face classifier head on a (B, D) embedding: pre-classifier, dropout, D -> K."""

    pre_classifier: bool = False  # a D x D dense layer with ReLU first (DistilBertForSequenceClassification)
    dropout: float = 0.0  # dropout before the final D -> K layer (the encoder config's classifier dropout)


class CoverNetHead(nn.Module):
    """(B, D) embedding + (B, 3) agent state -> (B, K) logits over the trajectory set."""

    def __init__(self, embed_dim: int, num_modes: int, config: HeadConfig = HeadConfig()) -> None:
        super().__init__()
        dims = [embed_dim + ASV_DIM, *config.hidden, num_modes]
        layers: list[nn.Module] = []
        for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:])):
            if i < len(dims) - 2:
                if config.dropout:
                    layers.append(nn.Dropout(config.dropout))
                layers += [nn.Linear(d_in, d_out), nn.ReLU()]
            else:
                layers.append(nn.Linear(d_in, d_out))  # final logits: no ReLU
        self.mlp = nn.Sequential(*layers)

    def forward(self, embedding: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([embedding, state], dim=1))  # (B, K)


class LinearHead(nn.Module):
    """(B, D) embedding -> (B, K) logits through a Hugging Face classifier head laid out as `layout`.

    The agent state is not read: in the paper's classifiers the encoder alone sees the scene (the text model
    gets the state through its prompt, the image model through the agent's faded history in the raster).
    """

    def __init__(self, embed_dim: int, num_modes: int, layout: ClassifierLayout = ClassifierLayout()) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        if layout.pre_classifier:
            layers += [nn.Linear(embed_dim, embed_dim), nn.ReLU()]
        if layout.dropout:
            layers.append(nn.Dropout(layout.dropout))
        layers.append(nn.Linear(embed_dim, num_modes))
        self.classifier = nn.Sequential(*layers)

    def forward(self, embedding: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.classifier(embedding)  # (B, K)


# kind -> builder(embed_dim, num_modes, head config, the encoder's classifier layout)
HEADS: dict[str, Callable[[int, int, HeadConfig, ClassifierLayout], nn.Module]] = {
    "linear": lambda embed_dim, num_modes, config, layout: LinearHead(embed_dim, num_modes, layout),
    "covernet": lambda embed_dim, num_modes, config, layout: CoverNetHead(embed_dim, num_modes, config),
}
assert tuple(HEADS) == HEAD_NAMES, "predictors.kinds.HEAD_NAMES lists the heads for the CLI"


def build_head(config: HeadConfig, embed_dim: int, num_modes: int, layout: ClassifierLayout) -> nn.Module:
    """The head of kind `config.kind` from a (B, embed_dim) embedding to (B, num_modes) logits."""
    return HEADS[config.kind](embed_dim, num_modes, config, layout)


def closest_mode(trajectory_set: torch.Tensor, ground_truth: torch.Tensor) -> torch.Tensor:
    """(K, T, 2) set, (B, T, 2) futures -> (B,) index of the set trajectory with the least mean pointwise L2."""
    d = torch.linalg.vector_norm(ground_truth[:, None] - trajectory_set[None], dim=-1)  # (B, K, T)
    return d.mean(-1).argmin(-1)  # (B,)


def covernet_loss(logits: torch.Tensor, ground_truth: torch.Tensor, trajectory_set: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of (B, K) logits to the closest set trajectory of each (B, T, 2) future."""
    target = closest_mode(trajectory_set.to(logits.device, ground_truth.dtype), ground_truth)  # (B,)
    return F.cross_entropy(logits, target)
