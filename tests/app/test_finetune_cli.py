"""A LoRA text model on the command line as a user runs it: `simeval train --finetune lora`, then `simeval
nuscenes` and `simeval replay`, each picking the cached LoRA checkpoint by `--finetune` (no
retraining), and the one-line errors of fine-tuning options that do not fit."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import predictors.train as T
from conftest import tiny_training_profile, trained_from_the_cli
from predictors.encoders import LoraSettings
from simeval.app.cli import main
from simeval.report import read_metrics_json

VERSION = "v1.0-trainval"
RANK = 4


@pytest.fixture(scope="module")
def lora_text(small_dataroot):
    """The cached default LoRA (rank 4) text checkpoint of the session dataset, trained by `simeval train`."""
    with trained_from_the_cli(small_dataroot, ["--model", "text", "--finetune", "lora", "--lora-rank", str(RANK)]) as argv:
        yield argv


def test_nuscenes_loads_the_lora_checkpoint(lora_text, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["nuscenes", *lora_text, "--limit", "8", "--open-loop-only", "--no-baselines", "--out", str(out)]) == 0
    assert "training it now" not in capsys.readouterr().out  # the checkpoint `simeval train` left in the cache
    _, results = read_metrics_json(out / "metrics.json")
    (text,) = results
    config = json.loads((Path(text.checkpoint) / "config.json").read_text())
    assert text.method == "text" and config["text"]["lora"]["rank"] == RANK and config["parts"]["start"].startswith("text-default")


def test_replay_drives_the_lora_checkpoint(lora_text, tmp_path, capsys):
    # highway loads a checkpoint through the same ModelRequest -> zoo.load_predictor path; driving it there in this
    # test would generate the embedded default dataset and train a second LoRA model on it (65 s)
    out = tmp_path / "replay"
    rc = main(["replay", *lora_text, "--baselines", "log", "--episodes", "1", "--horizon", "2", "--workers", "1",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert "training it now" not in capsys.readouterr().out
    run = json.loads((out / "run.json").read_text())
    assert run["finetune"] == "lora" and run["lora"]["rank"] == RANK
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(r["error"] is None and r["steps"] == 20 for r in rows)


def test_resume_refuses_other_finetune_settings(lora_text, tmp_path, capsys):
    out = tmp_path / "replay"
    common = ["--baselines", "log", "--episodes", "1", "--horizon", "1", "--workers", "1", "--out", str(out)]
    assert main(["replay", *lora_text, *common]) == 0
    capsys.readouterr()
    frozen = [a for a in lora_text if a not in ("--finetune", "lora", "--lora-rank", str(RANK))]
    assert main(["replay", *frozen, *common, "--resume"]) == 2
    assert "--resume: " in capsys.readouterr().err  # a frozen model's episodes never join the LoRA model's


def test_a_checkpoint_refuses_another_finetune_mode(lora_text, small_dataroot, tmp_path, capsys):
    from simeval.app.zoo import ensure_trained

    with pytest.MonkeyPatch.context() as m:
        m.setitem(T.PROFILES, "default", tiny_training_profile())
        folder = ensure_trained("text", small_dataroot, VERSION, finetune="lora", lora=LoraSettings(rank=RANK),
                                progress=False)
    base = ["show", "--model", "text", "--checkpoint", str(folder), "--dataroot", str(small_dataroot), "--version",
            VERSION, "--out", str(tmp_path / "x.png")]
    assert main([*base, "--finetune", "frozen"]) == 2
    assert "checkpoint's encoder trained lora, not frozen (--finetune)" in capsys.readouterr().err
    assert main([*base, "--finetune", "lora", "--lora-rank", "8"]) == 2
    assert "LoRA adapters have rank 4" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["nuscenes", "--model", "cv", "--finetune", "lora", "--open-loop-only"], "has no encoder to fine-tune"),
    (["nuscenes", "--model", "all", "--finetune", "lora"], "--finetune lora: is for one --model"),
    (["replay", "--model", "text", "--lora-rank", "4"], "--lora-rank: need --finetune lora"),
    (["highway", "--model", "joint", "--finetune", "full"], "train its image and text parts with --finetune"),
])
def test_bad_finetune_options_are_one_line_and_exit_2(argv, message, capsys, no_weights):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and sum("error" in line for line in err) == 1


def test_options_a_rule_based_predictor_cannot_take_are_refused_before_any_data_is_made(tmp_path, monkeypatch, capsys):
    home = tmp_path / "home"  # an empty cache: the embedded dataset would be generated into it first (~1 min)
    monkeypatch.setenv("SIMEVAL_HOME", str(home))
    assert main(["nuscenes", "--model", "cv", "--finetune", "lora", "--open-loop-only"]) == 2
    assert "has no encoder to fine-tune" in capsys.readouterr().err
    assert main(["highway", "--model", "lane-cv", "--decoder", "mtp"]) == 2
    assert "has no decoder" in capsys.readouterr().err
    assert not home.exists()
