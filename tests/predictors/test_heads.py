"""Heads: `linear` is each encoder's Hugging Face classifier head, `covernet` the devkit's; `simeval train --dry-run`
gives Table I's parameter counts; a `--head linear` model trains and reloads; old checkpoints load as covernet."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import predictors.encoders
import predictors.train as T
from conftest import dry_run, tiny_training_profile
from predictors.covernet import CoverNetHead, HeadConfig, LinearHead
from predictors.encoders import ImageEncoder, ImageEncoderConfig, TextEncoder, TextEncoderConfig
from predictors.models import CoverNetModel, ModelConfig, load_checkpoint, save_checkpoint
from predictors.trajectory_sets import TrajectorySet
from simeval.app.cli import main
from simeval.app.table_i import PAPER_ROWS, RESNET_50 as RESNET_50_NAME
from simeval.errors import UserError

VERSION = "v1.0-trainval"
RESNET_50 = ["--image-encoder", RESNET_50_NAME]
PAPER_TRAINED_ROWS = [row for row in PAPER_ROWS if row.trained]  # Table I's rows, its bracketed counts [M] with them


@pytest.mark.parametrize("row", PAPER_TRAINED_ROWS, ids=lambda row: row.slug)
def test_paper_profile_dry_run_counts_equal_table_i(row, capsys, no_weights):
    arch = dry_run(capsys, [*row.train_options(), "--profile", "paper"])
    assert arch["num_modes"] == row.modes
    assert abs(arch["parameters"] - row.paper_params_m * 1e6) <= 1e6, (row.label, row.modes, arch["parameters"])
    assert arch["parameters"] == sum(arch["parts"].values())
    if row.model == "joint":  # frozen encoders: only the blend layer and the classifier train
        assert arch["trainable"] == arch["parts"]["blend"] + arch["parts"]["head"]
        assert arch["parts"]["blend"] == (768 + 768) * 4096 + 4096
    else:  # the paper fine-tunes every weight of a unimodal model
        assert arch["trainable"] == arch["parameters"]


def test_dry_run_of_the_default_profile_and_heads(capsys, no_weights):
    """MiniLM and EfficientNet-Lite0 build from their configurations too; the head decides the count."""
    covernet = dry_run(capsys, ["--model", "joint", "--head", "covernet"])
    linear = dry_run(capsys, ["--model", "joint", "--head", "linear"])
    assert covernet["head"] == "covernet" and linear["head"] == "linear"
    assert covernet["parts"]["image"] == linear["parts"]["image"] and covernet["parts"]["text"] == 22_713_216
    assert linear["parts"]["head"] == 512 * 64 + 64  # the blend layer's 512 -> K
    assert covernet["parts"]["head"] > linear["parts"]["head"]
    default = dry_run(capsys, ["--model", "image"])
    assert default["head"] == "covernet" and default["trainable"] < default["parameters"]  # blocks kept frozen


@pytest.mark.parametrize("name, auto", [
    ("microsoft/resnet-50", "AutoModelForImageClassification"),
    ("microsoft/beit-base-patch16-224-pt22k-ft22k", "AutoModelForImageClassification"),
    ("distilbert-base-uncased", "AutoModelForSequenceClassification"),
    ("all-MiniLM-L6-v2", "AutoModelForSequenceClassification"),
])
def test_linear_head_is_the_hugging_face_classifier(name, auto):
    """Encoder + linear head has as many parameters as the transformers classifier of that architecture."""
    import transformers

    k = 415
    config = predictors.encoders.architecture_config(name)
    config.num_labels = k
    is_image = auto.endswith("ImageClassification")
    with torch.device("meta"):
        hf = getattr(transformers, auto).from_config(config)
        enc = (ImageEncoder(ImageEncoderConfig(model=name), pretrained=False) if is_image
               else TextEncoder(TextEncoderConfig(model=name), pretrained=False))
        head = LinearHead(enc.dim, k, enc.classifier_layout)
    ours = sum(p.numel() for m in (enc, head) for p in m.parameters())
    assert ours == sum(p.numel() for p in hf.parameters())
    hf_dropouts = [m.p for m in hf.modules() if isinstance(m, torch.nn.Dropout)][-1:]
    if not is_image:  # the classifier's dropout is the one right before the last layer
        assert [m.p for m in head.modules() if isinstance(m, torch.nn.Dropout)] == hf_dropouts


def test_linear_head_reads_no_state_and_covernet_does():
    torch.manual_seed(0)
    emb, state = torch.randn(5, 32), torch.randn(5, 3)
    for head, reads_state in ((LinearHead(32, 10), False), (CoverNetHead(32, 10, HeadConfig(hidden=(16,))), True)):
        head.eval()
        changed = not torch.equal(head(emb, state), head(emb, state + 1.0))
        assert changed == reads_state, type(head).__name__
        assert head(emb, state).shape == (5, 10)


def test_unknown_heads_are_refused():
    with pytest.raises(ValueError, match="'mlp'"):
        HeadConfig(kind="mlp")
    with pytest.raises(UserError, match="unknown head 'mlp'; known: linear, covernet"):
        T.head_of(T.PROFILES["default"], "mlp")


def test_unknown_head_on_the_command_line_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--model", "image", "--head", "mlp", "--dry-run"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--head" in err[0] and "'mlp'" in err[0]


def test_the_head_names_its_default_folder():
    prof = T.PROFILES["default"]
    assert T.folder_overrides(prof, head=prof.head.kind) == {}
    assert T.folder_overrides(prof, head="linear") == {"head": "linear"}


def test_a_checkpoint_without_a_head_kind_loads_as_covernet(tmp_path):
    ts = TrajectorySet(np.cumsum(np.random.default_rng(0).normal(0, 1, (20, 12, 2)), axis=1))
    cfg = ModelConfig("image", 20, ts.sha, image=ImageEncoderConfig(image_size=64, frozen_blocks=16),
                      head=HeadConfig(hidden=(32,)))
    save_checkpoint(tmp_path / "old", CoverNetModel(cfg, ts.trajectories))
    path = tmp_path / "old" / "config.json"
    written = json.loads(path.read_text())
    assert written["head"]["kind"] == "covernet"
    del written["head"]["kind"]  # as checkpoints were written before heads had kinds
    path.write_text(json.dumps(written))
    p = load_checkpoint(tmp_path / "old")
    assert p.model.config.head.kind == "covernet" and isinstance(p.model.head, CoverNetHead)


def test_tiny_linear_head_training_trains_and_reloads(small_dataroot, val_source, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(T.PROFILES, "default", tiny_training_profile())
    out = tmp_path / "text-linear"
    assert main(["train", "--model", "text", "--head", "linear", "--dataroot", str(small_dataroot),
                 "--version", VERSION, "--out", str(out)]) == 0
    assert "linear" in capsys.readouterr().out
    p = load_checkpoint(out, model="text")
    assert p.config["head"]["kind"] == "linear" and isinstance(p.model.head, LinearHead)
    hist = p.config["training"]["history"]
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    stored = set(load_file(str(out / "model.safetensors")))
    assert any(k.startswith("head.classifier.") for k in stored) and not any(k.startswith("head.mlp.") for k in stored)
    scenes = [val_source.scene(t) for t in val_source.tokens[:4]]
    first = p.predict(scenes)
    again = load_checkpoint(out, use_cache=False).predict(scenes)
    for a, b in zip(first, again):
        np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-6)
        assert abs(a.probabilities.sum() - 1) < 1e-9
