"""The raster's kept map and lane layers (issue 23): a raster drawn after others, reusing a map or lane layer kept
from them, is the raster drawn from scratch pixel for pixel, over the replans of a highway-env episode and of a
replay episode."""
from __future__ import annotations

import numpy as np
import pytest

from simeval.representations import raster, rasterize

REPLANS = 6
STEPS_PER_REPLAN = 5  # 2 Hz at 10 Hz steps, the default replanning rate


def _forget_layers() -> None:
    raster._map_layers().clear()
    raster._CANVAS_CACHE.__dict__.pop("lane_layers", None)


def _from_scratch(scene) -> np.ndarray:
    _forget_layers()
    return rasterize(scene)


def _highway_scenes(env_name: str) -> list:
    from scenarios.highway import SceneTracker, ego_to_idm, make_env

    env = make_env(env_name)
    env.reset(seed=0)
    ego_to_idm(env)
    tracker = SceneTracker(env)
    tracker.observe()
    scenes = []
    for k in range(REPLANS * STEPS_PER_REPLAN):
        if k % STEPS_PER_REPLAN == 0:
            scenes.append(tracker.scene())
        env.step(np.zeros(2, dtype=np.float32))
        tracker.observe()
    env.close()
    return scenes


def _replay_scenes(source) -> list:
    from simeval.gym.replay import NuScenesReplay

    env = NuScenesReplay(source=source)
    env.reset(seed=0)
    scenes = [env.scene]
    for _ in range(REPLANS - 1):
        for _ in range(STEPS_PER_REPLAN):
            env.advance(np.array([0.3, 0.1], dtype=np.float32))
        scenes.append(env.scene)
    return scenes


@pytest.mark.parametrize("where", ["highway-fast-v0", "merge-v0", "replay"])
def test_kept_layers_give_the_raster_drawn_from_scratch(where, request, monkeypatch):
    scenes = _replay_scenes(request.getfixturevalue("val_source")) if where == "replay" else _highway_scenes(where)
    fresh = [_from_scratch(scene) for scene in scenes]
    _forget_layers()
    drawn_lanes = []
    draw_lanes = raster._draw_lanes
    monkeypatch.setattr(raster, "_draw_lanes", lambda *args: drawn_lanes.append(1) or draw_lanes(*args))
    for _ in range(2):  # the second time round, every layer may come from those kept
        for scene, expected in zip(scenes, fresh):
            np.testing.assert_array_equal(rasterize(scene), expected)
    assert all(img.any() for img in fresh)
    if where == "highway-fast-v0":  # the ego drives straight along a straight road: one map layer for the episode,
        assert len(raster._map_layers()) == 1  # and its lanes repeat
        assert len(drawn_lanes) < REPLANS
