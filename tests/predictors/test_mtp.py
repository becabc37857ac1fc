"""The mtp decoder: its output layout and loss are the nuscenes-devkit's MTP / MTPLoss; every model kind trains
with it under either head, its checkpoints record decoder + M and no set, and they load only as what they are."""
from __future__ import annotations

import ast
import importlib.util
import math
import random
from pathlib import Path
from typing import List, Tuple

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch.nn import functional as F

import predictors.train as T
from conftest import interrupt_training_in_epoch, tiny_training_profile
from predictors.covernet import HeadConfig
from predictors.decoders import DECODERS
from predictors.encoders import TextEncoderConfig
from predictors.kinds import MTP_MODES
from predictors.models import CoverNetModel, ModelConfig, load_checkpoint, state_tensor
from simeval.app import zoo
from simeval.checks import check_predictor
from simeval.errors import UserError

VERSION = "v1.0-trainval"
MTP = DECODERS["mtp"]


def _devkit_mtp_loss() -> type:
    """The devkit's MTPLoss, unmodified: imported, or (its module imports torchvision, which cannot be installed
    beside the CPU torch here) its class definition taken out of the installed mtp.py and executed alone."""
    try:
        from nuscenes.prediction.models.mtp import MTPLoss as devkit_class
        return devkit_class
    except ModuleNotFoundError:
        spec = importlib.util.find_spec("nuscenes.prediction.models")
        tree = ast.parse(Path(spec.submodule_search_locations[0], "mtp.py").read_text())
        keep = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "MTPLoss"]
        namespace = {"math": math, "random": random, "torch": torch, "f": F, "List": List, "Tuple": Tuple}
        exec(compile(ast.Module(body=keep, type_ignores=[]), "mtp.py", "exec"), namespace)
        return namespace["MTPLoss"]


MTPLoss = _devkit_mtp_loss()


def devkit_loss(output: torch.Tensor, targets: torch.Tensor, num_modes: int, seed: int) -> torch.Tensor:
    """The devkit's MTPLoss of (B, W) outputs and (B, 12, 2) futures, its random draws from `seed`."""
    random.seed(seed)
    return MTPLoss(num_modes)(output, targets[:, None])


def random_batch(num_modes: int, batch: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, W) outputs and (B, 12, 2) futures; some futures point where no mode does (MTPLoss then draws a mode)."""
    g = torch.Generator().manual_seed(seed)
    output = torch.randn(batch, MTP.output_width(num_modes), generator=g) * 10
    targets = torch.randn(batch, 12, 2, generator=g).cumsum(dim=1) * 3
    return output, targets


@pytest.mark.parametrize("num_modes", [1, 3, 8])
def test_the_output_layout_is_the_devkit_mtps(num_modes):
    output, _ = random_batch(num_modes)
    assert output.shape[1] == num_modes * 12 * 2 + num_modes  # the devkit MTP's fc2 width for 6 s at 2 Hz
    trajectories, logits = MTP.modes(output, None)
    theirs_traj, theirs_logits = MTPLoss(num_modes)._get_trajectory_and_modes(output)
    assert trajectories.shape == (16, num_modes, 12, 2)
    assert torch.equal(trajectories, theirs_traj) and torch.equal(logits, theirs_logits)


@pytest.mark.parametrize("num_modes, seed", [(1, 0), (3, 1), (5, 2), (25, 3)])
def test_the_loss_equals_the_devkit_mtploss_on_random_tensors(num_modes, seed):
    output, targets = random_batch(num_modes, seed=seed)
    output.requires_grad_(True)
    random.seed(seed)
    ours = MTP.loss(output, targets, None)
    theirs = devkit_loss(output.detach(), targets, num_modes, seed)
    assert abs(float(ours) - float(theirs)) <= 1e-6
    ours.backward()  # it trains: gradients reach the trajectories and (with more than one mode) the logits
    assert float(output.grad[:, :-num_modes].abs().sum()) > 0
    assert (float(output.grad[:, -num_modes:].abs().sum()) > 0) == (num_modes > 1)


def test_the_model_loss_equals_the_devkit_mtploss_on_a_real_batch(val_source):
    scenes = [s for s in (val_source.scene(t) for t in val_source.tokens[:24]) if s.future_xy is not None]
    cfg = ModelConfig(model="text", num_modes=3, trajectory_set_sha="", decoder="mtp",
                      text=TextEncoderConfig(frozen=True, max_length=128), head=HeadConfig(hidden=(32,)))
    torch.manual_seed(0)
    model = CoverNetModel(cfg, None).eval()
    futures = torch.from_numpy(np.stack([s.future_xy for s in scenes]).astype(np.float32))
    with torch.no_grad():
        random.seed(5)
        output, loss = model(model.frozen_features(scenes), state_tensor(scenes), futures)
    assert output.shape == (len(scenes), 3 * 25)
    assert abs(float(loss) - float(devkit_loss(output, futures, 3, seed=5))) <= 1e-6


@pytest.fixture()
def tiny_profile(monkeypatch):
    monkeypatch.setitem(T.PROFILES, "default", tiny_training_profile())


@pytest.mark.parametrize("kind, head", [("text", "covernet"), ("text", "linear"), ("text-discrete", "covernet"),
                                        ("image", "linear"), ("joint", "covernet")])
def test_every_kind_trains_with_mtp_under_either_head(kind, head, small_dataroot, val_source, tmp_path, tiny_profile):
    folder = zoo.train_model(kind, dataroot=small_dataroot, version=VERSION, out=tmp_path / kind, head=head,
                             decoder="mtp", mtp_modes=3, progress=False)
    predictor = load_checkpoint(folder, model=kind, decoder="mtp", mtp_modes=3)
    cfg = predictor.config
    assert (cfg["decoder"], cfg["num_modes"], cfg["trajectory_set_sha"], cfg["head"]["kind"]) == ("mtp", 3, "", head)
    assert "trajectory_set" not in load_file(str(folder / "model.safetensors"))  # no set: M regressed trajectories
    assert predictor.trajectory_set is None and "MTP" in predictor.trajectory_set_label
    history = cfg["training"]["history"]
    assert all(np.isfinite(h["train_loss"]) and np.isfinite(h["val_loss"]) for h in history)
    scenes = [val_source.scene(t) for t in val_source.tokens[:4]]
    preds = predictor.predict(scenes)
    assert all(p.trajectories.shape == (3, 12, 2) for p in preds)
    assert not np.allclose(preds[0].trajectories, preds[1].trajectories)  # regressed per scene, not a fixed set
    check_predictor(predictor, scenes)


def test_mtp_training_resumes_exactly(small_dataroot, tmp_path, monkeypatch, tiny_profile):
    """MTPLoss draws a random mode when none is within 5 degrees: the draws follow (seed, epoch), so a run
    interrupted in its second epoch and resumed ends with the weights and losses of an uninterrupted one."""
    options = dict(dataroot=small_dataroot, version=VERSION, decoder="mtp", mtp_modes=4, progress=False)
    full = zoo.train_model("text", out=tmp_path / "full", **options)
    undo = interrupt_training_in_epoch(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        zoo.train_model("text", out=tmp_path / "cut", **options)
    undo()
    random.seed(123)  # whatever the process's own draws were, the resumed run's are its seed's
    resumed = zoo.train_model("text", out=tmp_path / "cut", resume=True, **options)
    a, b = load_file(str(full / "last.safetensors")), load_file(str(resumed / "last.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ha = load_checkpoint(full).config["training"]["history"]
    hb = load_checkpoint(resumed).config["training"]["history"]
    assert [h["val_loss"] for h in ha] == [h["val_loss"] for h in hb]


def test_the_default_folders_of_both_decoders_coexist(small_dataroot, tiny_profile):
    covernet = zoo.ensure_trained("text", small_dataroot, VERSION, progress=False)
    mtp = zoo.ensure_trained("text", small_dataroot, VERSION, decoder="mtp", progress=False)
    mtp3 = zoo.ensure_trained("text", small_dataroot, VERSION, decoder="mtp", mtp_modes=3, progress=False)
    assert len({covernet, mtp, mtp3}) == 3 and all(T.is_finished(f) for f in (covernet, mtp, mtp3))
    assert f"-mtp{MTP_MODES}-" in mtp.name and "-mtp3-" in mtp3.name
    assert load_checkpoint(covernet).config.get("decoder") == "covernet" and load_checkpoint(mtp).config["num_modes"] == MTP_MODES
    # each loads only as what it is, with one line saying why
    with pytest.raises(UserError, match="mtp decoder, not covernet"):
        load_checkpoint(mtp, decoder="covernet")
    with pytest.raises(UserError, match=r"covernet decoder with \d+ modes, not mtp with 3"):
        load_checkpoint(covernet, mtp_modes=3)
    with pytest.raises(UserError, match="no trajectory set"):
        zoo.load_predictor("text", str(mtp), dataroot=small_dataroot, version=VERSION, modes=64)
    with pytest.raises(UserError, match="no trajectory set"):
        zoo.ensure_trained("text", small_dataroot, VERSION, decoder="mtp", modes=64)


def test_checkpoints_written_before_decoders_load_as_covernet(small_dataroot, tiny_profile):
    import json

    folder = zoo.ensure_trained("text", small_dataroot, VERSION, progress=False)
    cfg = json.loads((folder / "config.json").read_text())
    cfg.pop("decoder")
    (folder / "config.json").write_text(json.dumps(cfg))
    predictor = load_checkpoint(folder, decoder="covernet")
    assert predictor.decoder == "covernet" and predictor.trajectory_set.shape == (cfg["num_modes"], 12, 2)
