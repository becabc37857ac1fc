"""simeval.checks: the built-in predictors and sources conform; broken ones get a message that names the fault."""
from __future__ import annotations

import numpy as np
import pytest

from simeval.checks import CheckError, check_predictor, check_source, reference_scenes
from simeval.predictor import Prediction, Predictor, make


@pytest.fixture(scope="module")
def source(val_source):
    return val_source


@pytest.fixture(scope="module")
def scenes(source):
    return [source.scene(t) for t in source.tokens[:4]]


@pytest.mark.parametrize("name", ["cv", "oracle"])
def test_builtin_physics_predictors_conform(name, scenes):
    check_predictor(make(name), scenes)


def test_a_covernet_checkpoint_conforms(scenes, tmp_path):
    import torch

    from predictors.covernet import HeadConfig
    from predictors.encoders import TextEncoderConfig
    from predictors.models import CoverNetModel, ModelConfig, load_checkpoint, save_checkpoint
    from predictors.trajectory_sets import TrajectorySet

    tset = TrajectorySet(np.cumsum(np.random.default_rng(0).normal(size=(7, 12, 2)), axis=1))
    cfg = ModelConfig(model="text", num_modes=len(tset), trajectory_set_sha=tset.sha,
                      text=TextEncoderConfig(frozen=True, max_length=128), head=HeadConfig(hidden=(16,)))
    torch.manual_seed(0)
    folder = save_checkpoint(tmp_path / "ckpt", CoverNetModel(cfg, tset.trajectories))
    check_predictor(load_checkpoint(folder, use_cache=False), scenes[:2])


@pytest.mark.parametrize("name", ["cv", "oracle", "lane-cv", "lane-idm"])
def test_without_scenes_the_reference_scenes_are_checked(name):
    check_predictor(make(name))  # the core's hand-made scenes: no dataset is read


def test_the_reference_scenes_ask_real_questions():
    scenes = reference_scenes()
    # constant velocity answers the straight cruise exactly and misses the turn by the arc's bend
    cv = make("cv").predict(scenes)
    np.testing.assert_allclose(cv[0].trajectories[0], scenes[0].future_xy, atol=1e-6)
    assert np.linalg.norm(cv[1].trajectories[0][-1] - scenes[1].future_xy[-1]) > 5.0
    with pytest.raises(CheckError, match="returned 4 predictions for 3 scenes"):
        check_predictor(_Broken("count"))  # the default scenes go through the same checks


def test_the_nuscenes_source_conforms(source):
    check_source(source)


class _Broken(Predictor):
    def __init__(self, fault):
        self.fault, self.calls = fault, 0

    def predict(self, scenes):
        self.calls += 1
        one = Prediction(np.zeros((1, 12, 2)), np.ones(1))
        if self.fault == "count":
            return [one] * (len(scenes) + 1)
        if self.fault == "type":
            return [{"trajectories": one.trajectories}] * len(scenes)
        if self.fault == "random":
            return [Prediction(np.full((1, 12, 2), float(self.calls)), np.ones(1)) for _ in scenes]
        return (one for _ in scenes)


@pytest.mark.parametrize("fault, message", [("count", "returned 5 predictions for 4 scenes"),
                                            ("type", "is a dict, not a simeval.predictor.Prediction"),
                                            ("random", "not deterministic"),
                                            ("generator", "must return a list")])
def test_broken_predictors_are_named(fault, message, scenes):
    with pytest.raises(CheckError, match=message):
        check_predictor(_Broken(fault), scenes)


def test_a_source_without_a_member_is_named():
    class NoFuture:
        tokens, split, fingerprint = ["a"], "val", "x"

        def scene(self, token):
            raise ValueError(token)

    with pytest.raises(CheckError, match="has no 'future_xy'"):
        check_source(NoFuture())
