"""LoRA fine-tuning (`--finetune lora`): a tiny MiniLM run trains only its adapters and head, stores only those and
reloads to the same predictions; `--dry-run` counts the adapters; the cached default folders of the fine-tuning
modes coexist; bad options are one line and exit 2."""
from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import predictors.train as T
from conftest import TINY_FINETUNING, dry_run, tiny_training_profile
from predictors.encoders import LoraSettings, is_lora_tensor
from predictors.models import CoverNetModel, CoverNetPredictor, ModelConfig, load_checkpoint, load_model
from simeval.app import zoo
from simeval.app.cli import main
from simeval.paths import cache_dir

VERSION = "v1.0-trainval"
MINILM_LAYERS, MINILM_HIDDEN = 6, 384  # all-MiniLM-L6-v2: 6 layers, query and value projections 384 -> 384


@pytest.fixture(scope="module")
def lora_run(small_dataroot, tmp_path_factory):
    """A tiny MiniLM text training run with rank-8 LoRA adapters on query and value."""
    with pytest.MonkeyPatch.context() as m:
        m.setitem(T.PROFILES, "default", tiny_training_profile())
        return zoo.train_model("text", dataroot=small_dataroot, version=VERSION, out=tmp_path_factory.mktemp("lora") / "r8",
                               progress=False, finetune="lora", lora=LoraSettings(rank=8))


@pytest.fixture(scope="module")
def val_scenes(val_source):
    return [val_source.scene(t) for t in val_source.tokens[:6]]


def test_lora_training_trains_only_adapters_and_head(lora_run):
    cfg = json.loads((lora_run / "config.json").read_text())
    hist = cfg["training"]["history"]
    assert len(hist) == TINY_FINETUNING["epochs"] and hist[-1]["train_loss"] < hist[0]["train_loss"]
    assert cfg["text"]["lora"] == {"rank": 8, "alpha": 16.0, "targets": ["query", "value"]}
    assert cfg["text"]["frozen"] is False  # the encoder runs at every step: its embeddings are not cached
    model, _ = load_model(lora_run)
    trainable = {name for name, p in model.named_parameters() if p.requires_grad}
    assert trainable and all(is_lora_tensor(n) or n.startswith("head.") for n in trainable)
    assert any(n.startswith("head.") for n in trainable)
    assert sum(model.get_parameter(n).numel() for n in trainable if is_lora_tensor(n)) == \
        MINILM_LAYERS * 2 * 8 * (MINILM_HIDDEN + MINILM_HIDDEN)


def test_lora_checkpoint_stores_adapters_and_head_only(lora_run):
    weights = load_file(str(lora_run / "model.safetensors"))
    assert set(weights) - {"trajectory_set"} and all(
        is_lora_tensor(k) or k.startswith("head.") for k in weights if k != "trajectory_set")
    adapters = {k: v for k, v in weights.items() if is_lora_tensor(k)}
    assert len(adapters) == MINILM_LAYERS * 2 * 2  # lora_A and lora_B of each query and value projection
    # peft starts B at zero: trained adapters have moved it, so they change what the encoder computes
    assert any(float(v.abs().max()) > 0 for k, v in adapters.items() if ".lora_B." in k)
    cfg = json.loads((lora_run / "config.json").read_text())
    assert cfg["pretrained"]["text"].startswith("all-MiniLM-L6-v2@")  # the base the adapters go on


def test_lora_checkpoint_reloads_to_the_same_predictions(lora_run, val_scenes):
    first = load_checkpoint(lora_run).predict(val_scenes)
    again = load_checkpoint(lora_run, use_cache=False).predict(val_scenes)
    for a, b in zip(first, again):
        np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-6)
        np.testing.assert_allclose(a.trajectories, b.trajectories)
    # the same head without the adapters' update predicts otherwise: the reload really applies them
    model, _ = load_model(lora_run)
    with model.text.model.disable_adapter(), torch.no_grad():
        feats = model.frozen_features(val_scenes, use_cache=False)
        plain = model.embed(feats)
    with torch.no_grad():
        adapted = model.embed(model.frozen_features(val_scenes, use_cache=False))
    assert not torch.allclose(plain, adapted)


def test_lora_stage_starts_at_the_frozen_checkpoint_exactly(lora_run, val_scenes):
    """The default profile keeps MiniLM frozen, so --finetune lora is its FinetuneStage: it begins from the frozen
    model's checkpoint (trained first), and with peft's adapters at zero that is the frozen model's output."""
    cfg = json.loads((lora_run / "config.json").read_text())
    start_name, digest = cfg["parts"]["start"].split("@")
    start = cache_dir() / "checkpoints" / start_name  # the default folder of the (tiny) frozen profile's text model
    assert start_name.startswith("text-default") and T.is_finished(start)
    assert digest == T.weights_digest(start)
    frozen_cfg = json.loads((start / "config.json").read_text())
    assert frozen_cfg["text"]["frozen"] is True and cfg["train_config"] == asdict(T.TrainConfig(**TINY_FINETUNING))
    assert cfg["text"]["dropout"] == 0.0  # the stage's: the frozen encoder's embeddings, fused attention on CPU
    untrained = CoverNetModel(ModelConfig.from_json({k: cfg[k] for k in ModelConfig.__dataclass_fields__ if k in cfg}),
                              torch.as_tensor(load_file(str(lora_run / "model.safetensors"))["trajectory_set"]))
    T.load_stage_start(untrained, start)
    ids = untrained.frozen_features(val_scenes[:2], use_cache=False)  # token ids: the encoder runs in embed
    with torch.no_grad():
        training = untrained.train().text.embed_features(ids)
        evaluating = untrained.eval().text.embed_features(ids)
    torch.testing.assert_close(training, evaluating)  # no dropout in the encoder: it trains on what it computes
    ours = CoverNetPredictor(untrained, cfg, use_cache=False).predict(val_scenes)
    theirs = load_checkpoint(start, use_cache=False).predict(val_scenes)
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-5)
    trained = load_checkpoint(lora_run, use_cache=False).predict(val_scenes)  # and training moved it from there
    assert any(not np.allclose(a.probabilities, b.probabilities, atol=1e-4) for a, b in zip(trained, theirs))


# (options, LoRA options, layers x targets x rank x (in + out)) by hand: MiniLM 6 x 384, DistilBERT and BEiT-B 768
@pytest.mark.parametrize("argv, lora_argv, adapters", [
    (["--model", "text"], [], 6 * 2 * 8 * (384 + 384)),
    (["--model", "text"], ["--lora-rank", "4", "--lora-targets", "query,key,value"], 6 * 3 * 4 * (384 + 384)),
    (["--model", "text", "--profile", "paper"], [], 6 * 2 * 8 * (768 + 768)),  # DistilBERT: q_lin, v_lin
    (["--model", "image", "--profile", "paper"], [], 12 * 2 * 8 * (768 + 768)),  # BEiT: q_proj, v_proj
], ids=["minilm-r8", "minilm-r4-qkv", "distilbert-r8", "beit-r8"])
def test_dry_run_counts_adapters_and_head(argv, lora_argv, adapters, capsys, no_weights):
    lora = dry_run(capsys, [*argv, "--finetune", "lora", *lora_argv])
    full = dry_run(capsys, [*argv, "--finetune", "full"])
    frozen = dry_run(capsys, [*argv, "--finetune", "frozen"])
    assert lora["finetune"] == "lora" and lora["lora"]["rank"] in (4, 8)
    assert lora["trainable"] == adapters + lora["parts"]["head"]
    assert lora["parameters"] == full["parameters"] + adapters
    assert full["trainable"] == full["parameters"] and frozen["trainable"] == frozen["parts"]["head"]


def test_finetune_modes_and_lora_settings_key_their_own_default_folders():
    prof = T.get_profile("default")
    keys = [T.folder_overrides(prof, finetune=f, lora=lora) for f, lora in
            [(None, None), ("frozen", None), ("full", None), ("lora", LoraSettings()), ("lora", LoraSettings(rank=4)),
             ("lora", LoraSettings(alpha=32.0)), ("lora", LoraSettings(targets=("query", "key", "value")))]]
    assert keys[0] == {}  # without --finetune the folder is the one it always was
    folders = {T.default_folder("text", "default", "tset", "data", key) for key in keys}
    assert len(folders) == len(keys)


@pytest.mark.parametrize("argv, message", [
    (["--finetune", "partial"], "invalid choice"),
    (["--finetune", "lora", "--lora-rank", "0"], "--lora-rank 0: must be at least 1"),
    (["--finetune", "lora", "--lora-alpha", "-1"], "--lora-alpha -1: must be positive"),
    (["--finetune", "lora", "--lora-rank", "x"], "invalid int value"),
    (["--finetune", "lora", "--lora-targets", "query,,value"], "expected comma-separated module names"),
    (["--finetune", "lora", "--lora-targets", "q_lin"], "no linear layer q_lin in the bert model"),
    (["--finetune", "full", "--lora-rank", "4"], "--lora-rank: need --finetune lora"),
    (["--lora-targets", "query"], "--lora-targets: need --finetune lora"),
    (["--finetune", "lora", "--model", "image"], "efficientnet-lite0 has no attention projections"),
    (["--finetune", "full", "--model", "joint"], "train its image and text parts with --finetune"),
])
def test_bad_finetune_options_are_one_line_and_exit_2(argv, message, capsys, no_weights):
    model = [] if "--model" in argv else ["--model", "text"]
    try:
        code = main(["train", *model, *argv, "--dry-run"])
    except SystemExit as exc:  # argparse's own checks (choices, types) exit through OneLineParser
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
