"""The CoverNet decoder: an MLP head giving logits over a fixed trajectory set, and its classification loss.

As in nuscenes-devkit `prediction/models/covernet.py` the agent state
(speed, acceleration, yaw rate) is concatenated to the encoder embedding and a
stack of dense layers maps it to one logit per set trajectory. Unlike the
devkit, the final layer has no ReLU: logits must be able to go negative for a
softmax to express "unlikely". The loss is cross-entropy to the set trajectory
closest to the ground truth by mean pointwise L2 distance (the devkit's
`ConstantLatticeLoss`), computed for the whole batch at once.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

ASV_DIM = 3  # agent state vector: speed [m/s], acceleration [m/s^2], yaw rate [rad/s]


@dataclass(frozen=True)
class HeadConfig:
    """Dense layers after the encoder embedding."""

    hidden: tuple[int, ...] = (4096,)  # hidden layer widths; the devkit's CoverNet default is [4096]
    dropout: float = 0.0  # dropout before each hidden layer (0 = none, as in the devkit)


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


def closest_mode(trajectory_set: torch.Tensor, ground_truth: torch.Tensor) -> torch.Tensor:
    """(K, T, 2) set, (B, T, 2) futures -> (B,) index of the set trajectory with the least mean pointwise L2."""
    d = torch.linalg.vector_norm(ground_truth[:, None] - trajectory_set[None], dim=-1)  # (B, K, T)
    return d.mean(-1).argmin(-1)  # (B,)


def covernet_loss(logits: torch.Tensor, ground_truth: torch.Tensor, trajectory_set: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of (B, K) logits to the closest set trajectory of each (B, T, 2) future."""
    target = closest_mode(trajectory_set.to(logits.device, ground_truth.dtype), ground_truth)  # (B,)
    return F.cross_entropy(logits, target)
