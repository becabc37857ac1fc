"""simeval.gym: both registered environments pass gymnasium's env checker; SceneObservation on any highway-env env."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import simeval.gym
from scenarios.highway import make_env
from simeval.gym import SceneObservation
from simeval.gym.wrappers import RASTER_SHAPE


def _check(env) -> None:
    with warnings.catch_warnings():
        # SceneObservation is a wrapper by design: the checker's "use env.unwrapped" advice does not apply
        warnings.filterwarnings("ignore", message=".*is different from the unwrapped version.*")
        check_env(env, skip_render_check=True)


def test_highway_env_passes_check_env():
    env = gym.make("simeval/Highway-v0")
    _check(env)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"raster", "prompt", "state"}
    assert obs["raster"].shape == RASTER_SHAPE and obs["raster"].dtype == np.uint8
    assert obs["state"].dtype == np.float32 and obs["state"][0] == pytest.approx(env.unwrapped.vehicle.speed)
    assert "Prediction Vehicle" in obs["prompt"]
    assert env.action_space.shape == (2,)
    env.close()


@pytest.mark.parametrize("name", ["merge-v0", "roundabout-v0"])
def test_scene_observation_wraps_any_highway_env(name):
    """merge and roundabout under continuous actions: their lane-change reward would raise without make_env's fix."""
    env = SceneObservation(make_env(name))
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    obs, reward, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert env.observation_space.contains(obs) and np.isfinite(reward)
    assert env.scene is not None and env.scene.target.speed_mps == pytest.approx(env.unwrapped.vehicle.speed)


def test_nuscenes_replay_passes_check_env(small_dataroot):
    from scenarios.nuscenes import NuScenesSource

    source = NuScenesSource(dataroot=small_dataroot, version="v1.0-trainval", split="val")
    env = gym.make("simeval/NuScenesReplay-v0", source=source)
    _check(env)
    obs, info = env.reset(seed=0)
    assert obs["raster"].shape == RASTER_SHAPE and "Prediction Vehicle" in obs["prompt"]
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        steps += 1
    u = env.unwrapped
    assert steps == u.max_steps  # the episode lasts the remaining log
    assert "collision" in info and "offroad" in info
