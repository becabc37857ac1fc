"""Reinforcement learning with stable-baselines3 on both registered envs: its check_env passes and PPO learns.

`obs_keys` / `raster_px` make the envs an RL client's: sb3 has no policy for the Text prompt, and NatureCNN on the
500 px raster is 57 M parameters. Torch runs on one thread here: on a loaded 2-core machine two threads made a
NatureCNN forward pass 10-100 x slower.
"""
from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import simeval.gym  # noqa: F401  (registers the environments)
from simeval.representations import rasterize

RL_KEYS = ("raster", "state")
RASTER_PX = 64
PPO_STEPS = 256
HIGHWAY = {"config": {"vehicles_count": 8, "duration": 10}}  # short episodes: PPO's resets are exercised too


@pytest.fixture()
def one_torch_thread():
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


@pytest.fixture(params=["simeval/Highway-v0", "simeval/NuScenesReplay-v0"])
def make(request, val_source):
    """make(**options) -> the env of the parameter with those options (the replay env on the session dataset)."""
    extra = HIGHWAY if request.param == "simeval/Highway-v0" else {"source": val_source, "horizon_s": 3.0}
    made = []

    def _make(**options):
        env = gym.make(request.param, **extra, **options)
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()


def _sb3_check(env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # sb3 warns about anything its policies would not take
        warnings.filterwarnings("ignore", message=".*is different from the unwrapped version.*")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        sb3_check_env(env)


@pytest.mark.parametrize("keys", [RL_KEYS, ("state",), ("raster",)])
def test_stable_baselines3_check_env_passes(make, keys):
    _sb3_check(make(obs_keys=keys, raster_px=RASTER_PX))


def test_highway_meta_actions_pass_stable_baselines3_check_env():
    env = gym.make("simeval/Highway-v0", action="meta", obs_keys=RL_KEYS, raster_px=RASTER_PX, **HIGHWAY)
    _sb3_check(env)
    assert isinstance(env.action_space, gym.spaces.Discrete)


def test_the_unwrapped_highway_env_has_a_real_observation_space():
    """highway-env's AttributesObservation had a bare Space: gymnasium's check_env raised NotImplementedError."""
    from gymnasium.utils.env_checker import check_env

    env = gym.make("simeval/Highway-v0").unwrapped
    assert isinstance(env.observation_space, gym.spaces.Dict)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(infinity|minimum|maximum).*")  # time has no bound
        check_env(env, skip_render_check=True)
        sb3_check_env(env)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_obs_keys_and_raster_px_choose_the_observation(make):
    env = make(obs_keys=RL_KEYS, raster_px=RASTER_PX)
    obs, _ = env.reset(seed=0)
    assert set(obs) == set(RL_KEYS) == set(env.observation_space.spaces)
    assert obs["raster"].shape == (RASTER_PX, RASTER_PX, 3) and obs["raster"].dtype == np.uint8
    assert env.observation_space.contains(obs)
    # the same 0.1 m/px window, area-averaged: the full raster of the same Scene, resampled
    full = rasterize(env.get_wrapper_attr("scene"))
    np.testing.assert_array_equal(obs["raster"], cv2.resize(full, (RASTER_PX, RASTER_PX), interpolation=cv2.INTER_AREA))
    obs, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert set(obs) == set(RL_KEYS) and env.observation_space.contains(obs)


@pytest.mark.parametrize("options, named", [
    ({"obs_keys": "raster"}, "obs_keys"), ({"obs_keys": ()}, "obs_keys"), ({"obs_keys": ("raster", "image")}, "obs_keys"),
    ({"obs_keys": ("state", "state")}, "obs_keys"), ({"raster_px": 0}, "raster_px"), ({"raster_px": 64.0}, "raster_px"),
    ({"raster_px": 501}, "raster_px"), ({"raster_px": True}, "raster_px"), ({"raster_px": "64"}, "raster_px")])
def test_bad_observation_options_name_the_valid_choices(make, options, named):
    with pytest.raises(ValueError, match=named) as refused:
        make(**options)
    assert ("'raster', 'prompt', 'state'" if named == "obs_keys" else "from 1 to 500") in str(refused.value)


def test_ppo_learns_on_the_env_and_predicts(make, one_torch_thread, tmp_path, monkeypatch):
    # sb3's logger makes a folder even when it writes nothing: here, not a new /tmp/SB3-<time> per run
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))
    sb3_folders = set(Path(tempfile.gettempdir()).glob("SB3-*"))
    env = make(obs_keys=RL_KEYS, raster_px=RASTER_PX)
    model = PPO("MultiInputPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=PPO_STEPS)
    assert set(Path(tempfile.gettempdir()).glob("SB3-*")) == sb3_folders
    assert model.num_timesteps >= PPO_STEPS
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters())), "PPO updated nothing"
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)
    env.step(action)
