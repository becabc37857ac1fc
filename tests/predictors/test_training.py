"""Training on generated nuScenes-format data: the loss goes down, checkpoints round-trip, resume is exact, joint reuses caches."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import predictors.models
import predictors.train as T
from simeval.app import zoo
from predictors.encoders import ImageEncoder, TextEncoder
from predictors.kinds import AGENTS_PROMPT_NEIGHBOURS
from predictors.models import CoverNetModel, ModelConfig, load_checkpoint, save_checkpoint
from predictors.trajectory_sets import TrajectorySet
from simeval.app.cli import main
from simeval.errors import UserError
from simeval.predictor import names
from conftest import interrupt_training_in_epoch, tiny_training_profile

VERSION = "v1.0-trainval"


@pytest.fixture()
def tiny_profile(monkeypatch):
    monkeypatch.setitem(T.PROFILES, "default", tiny_training_profile())


@pytest.fixture(scope="module")
def full_image_run(small_dataroot, tmp_path_factory):
    """A tiny image training run, uninterrupted."""
    with pytest.MonkeyPatch.context() as m:
        m.setitem(T.PROFILES, "default", tiny_training_profile())
        return _train(small_dataroot, tmp_path_factory.mktemp("runs") / "full", model="image")


@pytest.fixture(scope="module")
def val_scenes(val_source):
    return [val_source.scene(t) for t in val_source.tokens[:10]]


def _train(small_dataroot, out, **kw):
    args = dict(out=out, progress=False)
    args.update(kw)
    return zoo.train_model(dataroot=small_dataroot, version=VERSION, **args)


def test_tiny_image_training_lowers_the_loss_and_reloads_identically(full_image_run, val_scenes):
    folder = full_image_run
    p = load_checkpoint(folder)
    hist = p.config["training"]["history"]
    assert len(hist) == 3 and hist[-1]["train_loss"] < hist[0]["train_loss"]
    assert p.config["training"]["best_val_loss"] == min(h["val_loss"] for h in hist)
    # the config names what the checkpoint depends on
    for key in ("trajectory_set_sha", "profile", "data_fingerprint", "image", "pretrained"):
        assert p.config[key]
    lo, hi = p.config["data"]["future_speed_mps_p1_p99"]  # the speeds it has seen, for ood_speed_share
    assert 0.0 <= lo < hi < 40.0 and p.training_speed_range_mps == (lo, hi)
    # selected on train_val, so the val split it is reported on chose nothing
    assert p.config["data"]["train_split"] == "train" and p.config["data"]["selection_split"] == "train_val"
    preds = p.predict(val_scenes)
    assert len(preds) == len(val_scenes)
    assert preds[0].trajectories.shape == (p.config["num_modes"], 12, 2)
    assert all(abs(x.probabilities.sum() - 1) < 1e-9 for x in preds)
    # fresh process-equivalent: no feature cache, weights read again
    again = load_checkpoint(folder, use_cache=False).predict(val_scenes)
    for a, b in zip(preds, again):
        np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-6)
    assert p.num_parameters() > 4e6


def test_save_load_gives_identical_predictions(tmp_path, val_scenes):
    rng = np.random.default_rng(0)
    tset = np.cumsum(rng.normal(0, 1, (20, 12, 2)), axis=1)
    from predictors.encoders import ImageEncoderConfig
    from predictors.covernet import HeadConfig

    ts = TrajectorySet(tset)
    cfg = ModelConfig("image", 20, ts.sha, image=ImageEncoderConfig(image_size=64, frozen_blocks=12), head=HeadConfig((32,)))
    torch.manual_seed(1)
    model = CoverNetModel(cfg, ts.trajectories)
    with torch.no_grad():
        for prm in model.head.parameters():
            prm.add_(torch.randn_like(prm))
        model.image.net._blocks[15]._project_conv.weight.mul_(1.5)  # a trained (stored) layer differs from pre-trained
    save_checkpoint(tmp_path / "ck", model)
    p1 = predictors.models.CoverNetPredictor(model, {"model": "image"})
    p2 = load_checkpoint(tmp_path / "ck")
    for a, b in zip(p1.predict(val_scenes), p2.predict(val_scenes)):
        np.testing.assert_array_equal(a.probabilities, b.probabilities)
        np.testing.assert_array_equal(a.trajectories, b.trajectories)
    stored = load_file(str(tmp_path / "ck" / "model.safetensors"))
    assert not any(k.startswith("image.net._blocks.0.") for k in stored)  # pre-trained frozen layers are not stored
    assert "image.net._blocks.15._project_conv.weight" in stored


def test_resume_after_an_interruption_ends_like_an_uninterrupted_run(small_dataroot, tmp_path, monkeypatch, tiny_profile,
                                                                    full_image_run):
    full = full_image_run
    undo = interrupt_training_in_epoch(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        _train(small_dataroot, tmp_path / "cut", model="image")
    undo()
    with pytest.raises(UserError, match="--resume"):
        _train(small_dataroot, tmp_path / "cut", model="image")
    with pytest.raises(UserError, match="training settings"):
        _train(small_dataroot, tmp_path / "cut", model="image", resume=True, epochs=5)
    resumed = _train(small_dataroot, tmp_path / "cut", model="image", resume=True)
    a, b = load_file(str(full / "last.safetensors")), load_file(str(resumed / "last.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    ha = load_checkpoint(full).config["training"]["history"]
    hb = load_checkpoint(resumed).config["training"]["history"]
    assert [h["val_loss"] for h in ha] == [h["val_loss"] for h in hb]


def test_joint_trains_on_cached_frozen_embeddings(small_dataroot, monkeypatch, tiny_profile, val_scenes):
    image = zoo.ensure_trained("image", dataroot=small_dataroot, version=VERSION, progress=False)
    text = zoo.ensure_trained("text", dataroot=small_dataroot, version=VERSION, progress=False)

    def must_not_run(*a, **k):
        raise AssertionError("joint training re-ran a frozen encoder stage instead of using the cache")

    trained = []
    real_train = zoo.train

    def recording_train(model, *a, **k):
        trained.append(model)
        return real_train(model, *a, **k)

    with monkeypatch.context() as m:  # only the encoder patches; the tiny profile stays
        m.setattr(TextEncoder, "encode_ids", must_not_run)
        m.setattr(ImageEncoder, "_frozen_part", must_not_run)
        m.setattr(zoo, "train", recording_train)
        joint = zoo.ensure_trained("joint", dataroot=small_dataroot, version=VERSION, progress=False)
        # joint really trained here from the cached parts (a joint checkpoint already in the session's cache would
        # make this test vacuous: say so)
        assert trained == ["joint"], f"expected to train joint alone, trained {trained}"
        assert zoo.ensure_trained("joint", dataroot=small_dataroot, version=VERSION, progress=False) == joint  # cached
        assert trained == ["joint"]
    cfg = predictors.models.read_config(joint)
    assert cfg["model"] == "joint" and set(cfg["parts"]) == {"image", "text"}
    assert cfg["image"] == predictors.models.read_config(image)["image"]
    assert cfg["text"] == predictors.models.read_config(text)["text"]
    p = load_checkpoint(joint)
    trainable = {n for n, prm in p.model.named_parameters() if prm.requires_grad}
    assert trainable and all(n.startswith(("blend.", "head.")) for n in trainable)
    preds = p.predict(val_scenes[:3])
    assert [x.trajectories.shape for x in preds] == [(cfg["num_modes"], 12, 2)] * 3
    assert all(abs(x.probabilities.sum() - 1) < 1e-9 for x in preds)


@pytest.mark.parametrize("record, label", [
    ({"label": "official epsilon_8.pkl", "source": "/sets/epsilon_8.pkl"}, "official epsilon_8.pkl"),
    # recorded before labels were: the greedy cover's source names it, a file's source is its path
    ({"source": "greedy cover (eps 4 m) of the train futures of 0123", "epsilon_m": 4.0}, "greedy cover 4 m"),
    ({"source": "/sets/epsilon_2.pkl", "epsilon_m": 2.0}, "official epsilon_2.pkl"),
    ({"label": "my_set.pkl", "source": "/sets/my_set.pkl"}, "my_set.pkl"),  # a user's own file: by its name
    ({"source": "/sets/my_set.pkl"}, "my_set.pkl"),
    (None, "unrecorded set"),
])
def test_a_checkpoint_names_its_trajectory_set(record, label):
    assert predictors.models.trajectory_set_label({"trajectory_set": record}) == label


def test_checkpoint_mismatches_are_named(small_dataroot, tiny_profile):
    text = zoo.ensure_trained("text", dataroot=small_dataroot, version=VERSION, progress=False)
    with pytest.raises(UserError, match="trajectory set"):
        load_checkpoint(text, trajectory_set=TrajectorySet(np.zeros((3, 12, 2))))
    with pytest.raises(UserError, match="'text' model, not 'image'"):
        load_checkpoint(text, model="image")
    with pytest.raises(UserError, match="bezier prompts, not 'discretized'"):
        load_checkpoint(text, prompt="discretized")
    with pytest.raises(UserError, match="text encoder"):
        load_checkpoint(text, text_model="distilbert-base-uncased")
    with pytest.raises(UserError, match=", ".join(names())):  # the unknown name lists every registered one
        zoo.load_predictor("resnet")


def test_cli_train(small_dataroot, tmp_path, capsys, tiny_profile):
    import re

    args = ["train", "--model", "text-discrete", "--dataroot", str(small_dataroot), "--version", VERSION,
            "--epochs", "1", "--batch-size", "4", "--out", str(tmp_path / "td")]  # 8 samples: 2 batches
    assert main(args) == 0
    captured = capsys.readouterr()
    out = captured.out
    # the split it selected on, by name (train_val on v1.0-trainval: not the val split results are reported on)
    assert "best train_val loss" in out and "best val loss" not in out and "train_val loss" in out
    assert "discretized" in out and "greedy cover 8 m" in out
    bar = [s for s in re.split(r"[\r\n]", captured.err) if s.startswith("train text-discrete epoch 1/1")]
    assert any(re.search(r"\b2/2 .*loss=", s) for s in bar), bar  # the epoch's last batch, counted
    assert not any(re.search(r"\b0/2 .*loss=", s) for s in bar), bar  # a loss is never shown beside no batch
    assert main(args) == 2
    assert "already holds a training run" in capsys.readouterr().err
    assert main(args + ["--resume"]) == 0  # finished: nothing to do
    assert main(["train", "--model", "text", "--resume"]) == 2
    assert "--resume needs --out" in capsys.readouterr().err


def test_checkpoint_folder_depends_on_the_settings_of_that_model_only(monkeypatch):
    prof = T.PROFILES["default"]
    before = {k: T.default_folder(k, "default", "s", "f") for k in ("image", "text", "joint")}
    monkeypatch.setitem(T.PROFILES, "default", replace(prof, train={**prof.train, "joint": replace(prof.train["joint"], epochs=99)}))
    after = {k: T.default_folder(k, "default", "s", "f") for k in ("image", "text", "joint")}
    assert after["image"] == before["image"] and after["text"] == before["text"] and after["joint"] != before["joint"]
    monkeypatch.setitem(T.PROFILES, "default", replace(prof, image=replace(prof.image, image_size=96)))
    changed = {k: T.default_folder(k, "default", "s", "f") for k in ("image", "text", "joint")}
    assert changed["image"] != before["image"] and changed["joint"] != before["joint"] and changed["text"] == before["text"]


def test_a_scenes_prompt_is_written_once_per_process(monkeypatch, val_scenes):
    """The joint model's training reads the prompts its text part's training wrote: each Scene's prompt is
    written once (the same text as its writer gives), the repeat is read back."""
    import predictors.inputs
    import simeval.representations as R
    from predictors.inputs import scene_prompts

    written = []

    def counting(scene, *a, **k):
        written.append(scene.token)
        return real(scene, *a, **k)

    real = R.bezier_prompt
    monkeypatch.setattr(R, "bezier_prompt", counting)
    monkeypatch.setattr(predictors.inputs, "_WRITTEN", {})  # this process's earlier tests wrote none of them
    scenes = val_scenes[:4]
    first = scene_prompts("bezier-agents", scenes)
    assert first == [real(s, neighbours=AGENTS_PROMPT_NEIGHBOURS) for s in scenes] and len(written) == 4
    assert scene_prompts("bezier-agents", scenes) == first and len(written) == 4  # read back, not written
    assert scene_prompts("bezier", scenes[:1]) == [real(scenes[0])]  # another type: its own text
