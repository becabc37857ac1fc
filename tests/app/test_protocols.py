"""The closed loop's protocols hold for every kind: each policy is a `simeval.policy.Policy` and drives an episode,
each episode spec is an `Episode` of its registered kind, and a `ModelRequest` survives pickling and run.json."""
from __future__ import annotations

import json
import pickle

import pytest

from predictors.encoders import LoraSettings
from predictors.lane import LaneConstantVelocity, LaneIDM
from scenarios.highway import make_env
from simeval.app.batched import run_batched
from simeval.app.cli import build_parser
from simeval.app.episode import Drive, Episode, RunningEpisode, episode_kind, kinds, register
from simeval.app.episodes import EpisodeSpec, IdmPolicy, drive_highway, make_policy
from simeval.app.policy import PredictorPolicy
from simeval.app.replay import ReplaySpec
from simeval.app.request import SETTINGS_KEYS, ModelRequest
from simeval.policy import Policy
from simeval.predictor import make

STEPS = 12  # 1.2 s: three replans at 2 Hz


def _policies(env) -> dict[str, Policy]:
    return {"idm": IdmPolicy(env), "cv": PredictorPolicy(make("cv")),
            "lane-cv": PredictorPolicy(LaneConstantVelocity()), "lane-idm": PredictorPolicy(LaneIDM())}


@pytest.mark.parametrize("kind", ["idm", "cv", "lane-cv", "lane-idm"])
def test_every_policy_kind_is_a_policy_and_drives_an_episode(kind):
    env = make_env("highway-fast-v0")
    try:
        env.reset(seed=2)
        start_x = float(env.unwrapped.vehicle.position[0])
        policy = _policies(env)[kind]
        assert isinstance(policy, Policy)
        assert (policy.predictor is None) == (kind == "idm") and (policy.replans_next is False) == (kind == "idm")
        metrics = drive_highway(env, policy, max_steps=STEPS)
        assert metrics.steps == STEPS and not metrics.collision
        assert float(env.unwrapped.vehicle.position[0]) - start_x > 10.0  # it drove forward (> 8 m/s for 1.2 s)
        if kind == "idm":  # the ego was handed to highway-env's IDM, which ignores the neutral actions
            assert type(env.unwrapped.vehicle).__name__ == "IDMVehicle"
    finally:
        env.close()


def test_idm_is_a_policy_object_in_the_batched_runner():
    spec = EpisodeSpec("idm", seed=4, max_steps=6)
    env = make_env(spec.env)
    try:
        env.reset(seed=spec.seed)
        assert isinstance(make_policy(spec, env), IdmPolicy)
    finally:
        env.close()
    episode = spec.start(dict(spec.header))
    try:
        assert isinstance(episode, RunningEpisode) and isinstance(episode.drive, Drive)
        assert isinstance(episode.policy, Policy) and episode.policy.predictor is None
    finally:
        episode.close()
    (row,) = run_batched([spec])
    assert row["error"] is None and row["steps"] == 6 and row["select"] is None


def test_the_episode_kinds_are_registered_by_environment(val_source):
    assert {"highway", "nuscenes-replay"} <= set(kinds())
    assert episode_kind("highway") is EpisodeSpec and episode_kind("nuscenes-replay") is ReplaySpec
    token = val_source.tokens[0]
    for spec in (EpisodeSpec("cv"), ReplaySpec("log", token=token)):
        assert isinstance(spec, Episode)
        assert pickle.loads(pickle.dumps(spec)) == spec  # specs travel to process-pool and Ray workers
    with pytest.raises(ValueError, match="registered already"):
        register("highway", ReplaySpec)
    with pytest.raises(KeyError, match="highway"):
        episode_kind("no-such-env")
    with pytest.raises(TypeError, match="not a registered episode kind"):
        run_batched([_Unregistered()])


class _Unregistered:
    """An Episode by its shape, of no registered kind: the runners refuse it."""

    header = {"policy": "cv", "env": "nowhere", "action": "continuous", "seed": 0}
    label = "cv"

    def start(self, row):
        raise AssertionError("never started")

    def run(self):
        return run_batched([self])[0]


def test_a_model_request_round_trips_through_pickle_and_run_settings():
    request = ModelRequest("text", checkpoint="/ckpt", trajectory_set="epsilon_8.pkl", decoder="covernet",
                           finetune="lora", lora=LoraSettings(rank=4, alpha=8.0, targets=("query", "value")))
    assert pickle.loads(pickle.dumps(request)) == request
    settings = json.loads(json.dumps(request.to_settings()))
    assert tuple(settings) == SETTINGS_KEYS  # the keys run.json had before the request: --resume compares them
    assert settings["lora"] == {"rank": 4, "alpha": 8.0, "targets": ["query", "value"]}
    assert ModelRequest.from_settings("text", settings) == request
    assert ModelRequest.from_settings("cv", ModelRequest("cv").to_settings()) == ModelRequest("cv")


def test_a_command_builds_its_request_from_its_options():
    args = build_parser().parse_args(["highway", "--model", "text", "--checkpoint", "/ckpt", "--finetune", "lora",
                                      "--lora-rank", "4", "--lora-targets", "query, value"])
    request = ModelRequest.from_args(args)
    assert request == ModelRequest("text", checkpoint="/ckpt", finetune="lora",
                                   lora=LoraSettings(rank=4, targets=("query", "value")))
    assert request.baseline("cv") == ModelRequest("cv")  # a baseline takes none of the model's options
    args = build_parser().parse_args(["nuscenes", "--model", "cv", "--batch-size", "8", "--device", "cpu"])
    assert ModelRequest.from_args(args) == ModelRequest("cv", batch_size=8, device="cpu")
