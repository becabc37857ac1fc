"""CoverNet head and loss: the batched loss equals a per-sample loop and the devkit's ConstantLatticeLoss."""
from __future__ import annotations

import ast
import importlib.util
from pathlib import Path
from typing import Callable, Union

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from predictors.covernet import CoverNetHead, HeadConfig, closest_mode, covernet_loss


def _devkit_covernet_functions() -> dict:
    """`mean_pointwise_l2_distance` and `ConstantLatticeLoss` from the devkit's covernet.py, unmodified.

    The module itself imports its backbones from torchvision, which cannot be installed beside the CPU
    torch here, so the two definitions are taken out of the installed source file and executed alone.
    """
    spec = importlib.util.find_spec("nuscenes.prediction.models")
    source = Path(spec.submodule_search_locations[0], "covernet.py").read_text()
    tree = ast.parse(source)
    keep = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))
            and n.name in ("mean_pointwise_l2_distance", "ConstantLatticeLoss")]
    assert len(keep) == 2
    namespace = {"np": np, "torch": torch, "f": F, "Callable": Callable, "Union": Union}
    exec(compile(ast.Module(body=keep, type_ignores=[]), "covernet.py", "exec"), namespace)
    return namespace


_DEVKIT = _devkit_covernet_functions()
ConstantLatticeLoss = _DEVKIT["ConstantLatticeLoss"]
mean_pointwise_l2_distance = _DEVKIT["mean_pointwise_l2_distance"]


def _data(b: int, k: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    lattice = torch.randn(k, 12, 2, generator=g) * 5
    gt = torch.randn(b, 12, 2, generator=g) * 5
    logits = torch.randn(b, k, generator=g) * 3
    return lattice, gt, logits


@pytest.mark.parametrize("b,k", [(1, 5), (17, 64), (8, 415)])
def test_batched_loss_equals_a_per_sample_loop(b, k):
    lattice, gt, logits = _data(b, k)
    per_sample = []
    for i in range(b):
        d = [float(torch.sqrt(((lattice[j] - gt[i]) ** 2).sum(-1)).mean()) for j in range(k)]
        per_sample.append(F.cross_entropy(logits[i:i + 1], torch.tensor([int(np.argmin(d))])))
    expected = torch.stack(per_sample).mean()
    torch.testing.assert_close(covernet_loss(logits, gt, lattice), expected)


def test_loss_and_target_equal_the_devkit():
    lattice, gt, logits = _data(12, 64, seed=3)
    devkit = ConstantLatticeLoss(lattice.numpy())(logits, gt[:, None])
    torch.testing.assert_close(covernet_loss(logits, gt, lattice), devkit)
    ours = closest_mode(lattice, gt)
    assert ours.tolist() == [int(mean_pointwise_l2_distance(lattice, g[None])) for g in gt]


def test_loss_has_gradients_for_every_sample():
    lattice, gt, logits = _data(6, 10)
    logits.requires_grad_(True)
    covernet_loss(logits, gt, lattice).backward()
    assert torch.all(logits.grad.abs().sum(1) > 0)


def test_head_logits_can_be_negative():
    # the devkit applies ReLU to its final layer; ours must not, or softmax could not rank modes down
    torch.manual_seed(0)
    head = CoverNetHead(32, 64, HeadConfig(hidden=(16,)))
    logits = head(torch.randn(20, 32), torch.randn(20, 3))
    assert logits.shape == (20, 64)
    assert (logits < 0).any()
    assert not isinstance(head.mlp[-1], torch.nn.ReLU)
