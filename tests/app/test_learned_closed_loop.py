"""A learned predictor driven closed loop: a tiny trained text model through the plan + tracker, in highway-env
and in nuScenes replay, on the command line as a user runs it."""
from __future__ import annotations

import json

from simeval.app import zoo
from simeval.app.cli import main
from simeval.app.episodes import EpisodeSpec, run_highway_episode
from simeval.app.request import ModelRequest
from simeval.app.runs import run_episodes

VERSION = "v1.0-trainval"


def test_a_trained_model_drives_a_highway_episode(text_checkpoint):
    row = run_highway_episode(EpisodeSpec(ModelRequest("text", checkpoint=str(text_checkpoint)), seed=3, max_steps=30))
    assert row["error"] is None, row["error"]
    assert row["steps"] == 30 or row["collision"]  # it drove until the cap (or crashed trying)
    assert 0.0 <= row["score"] <= 1.0 and row["distance_m"] > 10.0
    assert row["ood_speed_share"] is not None  # the checkpoint's training speeds are known


def test_a_trained_model_gives_the_same_rows_batched(text_checkpoint, tmp_path, monkeypatch):
    """Three episodes stepped together, their prompts encoded in one batch, give the rows they give alone."""
    specs = [EpisodeSpec(ModelRequest("text", checkpoint=str(text_checkpoint)), seed=s, max_steps=m)
             for s, m in ((3, 20), (4, 8), (5, 14))]
    # the process's predictor for these specs, made to encode every batch instead of reading the feature cache
    # (which would hand the batched run the embeddings the first run computed one Scene at a time)
    monkeypatch.setattr(zoo.load_predictor("text", str(text_checkpoint)), "use_cache", False)
    alone = run_episodes(specs, tmp_path / "alone.jsonl", progress=False)
    run_episodes(specs, tmp_path / "batched.jsonl", progress=False, envs_per_worker=3)
    assert all(r["error"] is None for r in alone)
    assert (tmp_path / "alone.jsonl").read_bytes() == (tmp_path / "batched.jsonl").read_bytes()


def test_a_trained_model_drives_replay_from_the_command_line(text_checkpoint, small_dataroot, tmp_path, capsys):
    out = tmp_path / "replay"
    rc = main(["replay", "--model", "text", "--checkpoint", str(text_checkpoint), "--baselines", "log", "--episodes", "2",
               "--horizon", "3", "--select", "argmax", "safe", "--workers", "1", "--dataroot", str(small_dataroot),
               "--version", VERSION, "--out", str(out)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "text[safe]" in table and "text[safe]: took another mode than the arg-max" in table
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [(r["policy"], r["select"]) for r in rows] == [("text", "argmax")] * 2 + [("text", "safe")] * 2 + [("log", "argmax")] * 2
    assert all(r["error"] is None and r["steps"] == 30 and r["ood_speed_share"] is not None for r in rows if r["policy"] == "text")
