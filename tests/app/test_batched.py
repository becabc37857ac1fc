"""Batched stepping (simeval.app.batched): N episodes stepped together, one predict per replanning step, the same rows
as N episodes alone."""
from __future__ import annotations

import pytest

from simeval.app.batched import run_batched
from simeval.app.cli import main
from simeval.app.episodes import EpisodeSpec
from simeval.app.policy import replan_every
from simeval.app.replay import ReplaySpec
from simeval.app.runs import run_episodes
from simeval.app.zoo import load_predictor
from simeval.gym.replay import POLICY_DT_S

REPLAN_EVERY = replan_every(2.0, POLICY_DT_S)  # steps between replans at the default 2 Hz


@pytest.fixture
def cv_batches(monkeypatch):
    """The sizes of the Scene batches the process-wide `cv` predictor is asked to predict, in call order."""
    predictor = load_predictor("cv")
    sizes: list[int] = []
    predict = predictor.predict

    def recording(scenes):
        sizes.append(len(scenes))
        return predict(scenes)

    monkeypatch.setattr(predictor, "predict", recording)
    return sizes


def test_batched_rows_are_byte_identical_to_one_at_a_time(tmp_path):
    # physics models and every strategy, episodes of different lengths, an idm episode and a chunk boundary
    # inside a policy's episodes (7 specs in chunks of 3)
    specs = ([EpisodeSpec("cv", seed=s, max_steps=m) for s, m in ((0, 23), (1, 9), (2, 31))]
             + [EpisodeSpec("lane-cv", seed=3, max_steps=17, select=sel) for sel in ("hysteresis", "expected", "safe")]
             + [EpisodeSpec("idm", seed=4, max_steps=12)])
    alone = run_episodes(specs, tmp_path / "alone.jsonl", progress=False)
    batched = run_episodes(specs, tmp_path / "batched.jsonl", progress=False, envs_per_worker=3)
    assert all(r["error"] is None for r in alone)
    assert len({r["steps"] for r in alone}) > 2  # the episodes really differ in length
    assert (tmp_path / "alone.jsonl").read_bytes() == (tmp_path / "batched.jsonl").read_bytes()
    assert batched == alone


def test_one_predict_per_replanning_step_and_finished_episodes_drop_out(cv_batches):
    specs = [EpisodeSpec("cv", seed=s, max_steps=m) for s, m in ((0, 40), (1, 13), (2, 27))]
    rows = run_batched(specs)
    assert all(r["error"] is None for r in rows)
    steps = [r["steps"] for r in rows]
    # every episode replans at steps 0, 5, 10, ... of its own: one call per such step with the episodes still running
    expected = [sum(k < n for n in steps) for k in range(0, max(steps), REPLAN_EVERY)]
    assert cv_batches == expected
    assert expected[0] == 3 and expected[-1] == 1  # batched at the start, alone once the shorter ones ended


def test_an_episode_that_fails_leaves_the_batch_and_the_others_give_their_rows():
    specs = [EpisodeSpec("cv", seed=0, max_steps=12), EpisodeSpec("no-such-model"), EpisodeSpec("cv", seed=1, max_steps=8)]
    rows = run_batched(specs)
    assert rows == [spec.run() for spec in specs]
    assert "no-such-model" in rows[1]["error"] and rows[0]["error"] is None and rows[2]["error"] is None


def test_a_batch_whose_prediction_raises_is_predicted_scene_by_scene(monkeypatch):
    """A predictor that fails on batches (but not on one Scene) still gives every episode the row it has alone."""
    specs = [EpisodeSpec("cv", seed=s, max_steps=11) for s in (0, 1)]
    alone = [spec.run() for spec in specs]
    predictor = load_predictor("cv")
    predict = predictor.predict

    def one_at_a_time(scenes):
        if len(scenes) > 1:
            raise RuntimeError("this predictor takes one Scene at a time")
        return predict(scenes)

    monkeypatch.setattr(predictor, "predict", one_at_a_time)
    assert run_batched(specs) == alone


def test_batched_replay_rows_are_byte_identical(val_source, small_dataroot, tmp_path):
    from simeval.gym.replay import replay_starts

    tokens = replay_starts(val_source)[:2]
    specs = [ReplaySpec(p, token=t, dataroot=str(small_dataroot), version="v1.0-trainval", split="val",
                        horizon_s=h) for p in ("lane-cv", "log") for t, h in zip(tokens, (1.2, 2.0))]
    run_episodes(specs, tmp_path / "alone.jsonl", progress=False)
    rows = run_episodes(specs, tmp_path / "batched.jsonl", progress=False, envs_per_worker=3)
    assert all(r["error"] is None for r in rows) and {r["steps"] for r in rows} == {12, 20}
    assert (tmp_path / "alone.jsonl").read_bytes() == (tmp_path / "batched.jsonl").read_bytes()


def test_envs_per_worker_on_the_command_line(tmp_path, capsys):
    # one episode per policy: cv and idm stepped together in one chunk of 2
    common = ["highway", "--model", "cv", "--baselines", "idm", "--episodes", "1", "--workers", "1", "--overwrite"]
    assert main(common + ["--out", str(tmp_path / "one")]) == 0
    assert main(common + ["--envs-per-worker", "2", "--out", str(tmp_path / "two")]) == 0
    assert (tmp_path / "one" / "episodes.jsonl").read_bytes() == (tmp_path / "two" / "episodes.jsonl").read_bytes()
    capsys.readouterr()
    assert main(common + ["--envs-per-worker", "0", "--out", str(tmp_path / "bad")]) == 2
    assert "--envs-per-worker 0: must be at least 1" in capsys.readouterr().err
