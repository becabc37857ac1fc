"""gymnasium.make_vec on simeval's registered environments: stacked observations, the same per env as alone."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import simeval.gym  # noqa: F401  (registers the environments)
from simeval.gym.wrappers import RASTER_SHAPE, STATE_SIZE

N = 2
STEPS = 3
# a different action per env, so an env that received its neighbour's would show
ACTIONS = np.array([[0.3, -0.1], [-0.2, 0.05]], dtype=np.float32)


def _single_run(env_id: str, seed: int, action: np.ndarray, **kwargs) -> list[dict]:
    """The observations of one env alone: after reset(seed), then after each of STEPS steps of `action`."""
    env = gym.make(env_id, **kwargs)
    try:
        obs = [env.reset(seed=seed)[0]]
        for _ in range(STEPS):
            obs.append(env.step(action)[0])
        return obs
    finally:
        env.close()


def _assert_batch(batch: dict, singles: list[dict], space) -> None:
    assert set(batch) == {"raster", "prompt", "state"}
    assert batch["raster"].shape == (N, *RASTER_SHAPE) and batch["raster"].dtype == np.uint8
    assert batch["state"].shape == (N, STATE_SIZE) and batch["state"].dtype == np.float32
    assert isinstance(batch["prompt"], tuple) and len(batch["prompt"]) == N
    assert all(isinstance(p, str) and "Prediction Vehicle" in p for p in batch["prompt"])
    assert space.contains(batch)
    for i, single in enumerate(singles):
        np.testing.assert_array_equal(batch["raster"][i], single["raster"])
        np.testing.assert_array_equal(batch["state"][i], single["state"])
        assert batch["prompt"][i] == single["prompt"]


def _check_vector_env(env_id: str, mode: str, seed: int, **kwargs) -> None:
    # make_vec's reset(seed=s) seeds env i with s + i
    singles = [_single_run(env_id, seed + i, ACTIONS[i], **kwargs) for i in range(N)]
    envs = gym.make_vec(env_id, num_envs=N, vectorization_mode=mode, vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}, **kwargs)
    try:
        assert envs.action_space.shape == (N, 2)
        batch, _ = envs.reset(seed=seed)
        _assert_batch(batch, [s[0] for s in singles], envs.observation_space)
        for t in range(1, STEPS + 1):
            batch, reward, terminated, truncated, _ = envs.step(ACTIONS)
            assert reward.shape == (N,) and np.isfinite(reward).all()
            assert not (terminated | truncated).any()  # a few steps: no episode ends (no autoreset mixes in)
            _assert_batch(batch, [s[t] for s in singles], envs.observation_space)
    finally:
        envs.close()


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_highway_make_vec_stacks_the_single_envs(mode):
    _check_vector_env("simeval/Highway-v0", mode, seed=5)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_replay_make_vec_stacks_the_single_envs(mode, small_dataroot):
    # each env opens the dataset from its dataroot (async workers get the arguments, not a loaded NuScenes);
    # with no token the reset seed picks the episode, so the two envs replay different ones
    _check_vector_env("simeval/NuScenesReplay-v0", mode, seed=0, dataroot=str(small_dataroot),
                      version="v1.0-trainval", split="val")
