"""A user's predictor runs wherever a built-in one does: by import path, or as an installed entry-point plugin."""
from __future__ import annotations

import json
import textwrap

import pytest

import simeval.predictor as registry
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
