"""A user's predictor runs wherever a built-in one does: by import path, or as an installed entry-point plugin."""
from __future__ import annotations

import json
import textwrap
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import predictors.train as T
import simeval.predictor as registry
from conftest import VERSION, tiny_training_profile
from predictors.kinds import KINDS, JOINT_TEXT_PART
from predictors.models import read_config
from simeval.app import zoo
from simeval.app.cli import build_parser, main
from simeval.errors import UserError

PLUGIN = '''
import numpy as np
from simeval.predictor import Prediction, Predictor


class Straight(Predictor):
    """Straight ahead at the current speed, and a slower copy."""

    uses_text = True  # claims a text input, so Table I marks it

    def __init__(self, slow=0.5):
        self.slow = slow

    def predict(self, scenes):
        out = []
        for s in scenes:
            t = np.arange(1, 13) / 2.0
            fast = np.stack([np.zeros(12), s.target.speed_mps * t], axis=1)
            out.append(Prediction(np.stack([fast, fast * self.slow]), np.array([0.75, 0.25])))
        return out


def make(device="cpu", unused_by_simeval=None):
    assert device == "cpu"
    return Straight()
'''


@pytest.fixture()
def plugin(tmp_path, monkeypatch):
    (tmp_path / "my_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_nuscenes_evaluates_a_predictor_given_by_import_path(plugin, small_dataroot, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["nuscenes", "--model", "my_plugin:make", "--dataroot", str(small_dataroot), "--limit", "6",
               "--out", str(out), "--open-loop-only"])
    assert rc == 0, capsys.readouterr().err
    row = json.loads((out / "metrics.json").read_text())["models"][-1]  # below the physics baselines
    assert row["method"] == "my_plugin:make" and row["modes"] == 2 and row["text"] and not row["image"]
    records = json.loads((out / "submission_my_plugin-make.json").read_text())
    assert len(records) == 6 and all(r["probabilities"] == [0.75, 0.25] for r in records)


def test_entry_point_plugins_are_registered_by_name(plugin, monkeypatch):
    dist = plugin / "my_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(textwrap.dedent("""
        [simeval.predictors]
        straight = my_plugin:make
    """))
    monkeypatch.setattr(registry, "_REGISTRY", {})
    monkeypatch.setattr(registry, "_entry_points_loaded", False)
    assert "straight" in registry.names() and "cv" in registry.names()
    predictor = zoo.load_predictor("straight")
    assert predictor.name == "straight" and predictor.uses_text
    nuscenes_help = build_parser()._subparsers._group_actions[0].choices["nuscenes"].format_help()
    assert "straight" in nuscenes_help  # --model's help lists the registry


def test_a_factory_gets_only_the_keyword_arguments_it_takes(plugin):
    p = registry.make("my_plugin:Straight", slow=0.25, device="cuda", dataroot="/nowhere")
    assert p.slow == 0.25 and p.name == "my_plugin:Straight"


def test_bad_names_and_checkpoints_are_one_line_user_errors(plugin, tmp_path):
    with pytest.raises(UserError, match="unknown predictor 'resnet'; known: cv, "):
        zoo.load_predictor("resnet")
    with pytest.raises(UserError, match="cannot import module 'no_such_module'"):
        zoo.load_predictor("no_such_module:make")
    with pytest.raises(UserError, match="has no attribute 'missing'"):
        zoo.load_predictor("my_plugin:missing")
    with pytest.raises(UserError, match="takes no checkpoint"):
        zoo.load_predictor("cv", checkpoint=str(tmp_path))
    with pytest.raises(UserError, match="no such checkpoint folder"):
        zoo.load_predictor("joint", checkpoint=str(tmp_path / "absent"))


def test_register_refuses_a_duplicate_name():
    with pytest.raises(ValueError, match="registered twice"):
        registry.register("cv", lambda: None)


def test_every_trained_kind_is_an_entry_point_of_its_zoo_factory():
    toml = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())
    registered = toml["project"]["entry-points"]["simeval.predictors"]
    for kind in KINDS:
        assert registered[kind] == f"simeval.app.zoo:{kind.replace('-', '_')}"
        assert getattr(zoo, kind.replace("-", "_")).__name__ == kind.replace("-", "_")
    assert {"text-agents", "joint-agents"} <= set(registry.names())  # installed: the metadata is pyproject's


def _moved_neighbour(scene):
    """`scene` with its nearest other agent 3 m further to the left (the raster and the agents prompt see it)."""
    nearest = min(range(len(scene.agents)), key=lambda i: float(np.hypot(*scene.agents[i].xy)))
    agents = list(scene.agents)
    agents[nearest] = replace(agents[nearest], xy=agents[nearest].xy + (-3.0, 0.0))
    return replace(scene, agents=tuple(agents))


def test_agents_models_train_on_first_use_and_see_the_neighbours(small_dataroot, val_source, monkeypatch):
    monkeypatch.setitem(T.PROFILES, "default", tiny_training_profile(epochs=1, max_train=8, max_val=8))
    load = {kind: zoo.load_predictor(kind, dataroot=str(small_dataroot), version=VERSION)
            for kind in ("text", "text-agents", "joint-agents")}
    folders = {kind: p.checkpoint for kind, p in load.items()}
    assert len(set(folders.values())) == 3 and folders["text-agents"].name.startswith("text-agents-")
    assert (load["text-agents"].name, load["text-agents"].prompt, load["joint-agents"].prompt) == \
        ("text-agents", "bezier-agents", "bezier-agents")
    assert load["joint-agents"].uses_image and load["joint-agents"].uses_text
    joint = read_config(folders["joint-agents"])
    assert JOINT_TEXT_PART["joint-agents"] == "text-agents"
    assert joint["parts"]["text"].startswith(folders["text-agents"].name + "@")  # its text part lists agents too
    scene = next(s for s in (val_source.scene(t) for t in val_source.tokens) if s.agents)
    moved = _moved_neighbour(scene)
    def probs(kind, s):
        return load[kind].predict([s])[0].probabilities
    np.testing.assert_array_equal(probs("text", scene), probs("text", moved))  # the figure's prompt is blind to it
    assert np.abs(probs("text-agents", scene) - probs("text-agents", moved)).max() > 0
