"""Every command on a v1.0-mini dataroot: the mini splits by default (trained on mini_train less a held-out share of
its scenes, selected on that share, reported on mini_val), and a split the mini tables lack is a one-line error."""
from __future__ import annotations

import json

import pytest
from nuscenes.eval.prediction.splits import get_prediction_challenge_split

import predictors.train as T
from conftest import MINI_VERSION, tiny_training_profile
from scenarios.nuscenes import HELD_OUT_SPLITS, default_split, held_out_scenes, version_splits
from simeval.app import zoo
from simeval.app.cli import main
from simeval.predictor import names
from simeval.report import read_metrics_json
from simeval.submission import load_submission


@pytest.fixture(scope="module", autouse=True)
def tiny_training():
    """Every model trained here (the zoo's default checkpoints included) trains one epoch on a handful of samples."""
    with pytest.MonkeyPatch.context() as m:
        m.setitem(T.PROFILES, "default", tiny_training_profile(epochs=1, max_train=8, max_val=8))
        yield


def _scene_names(source, tokens) -> set[str]:
    nusc = source.nusc
    return {nusc.get("scene", nusc.get("sample", t.split("_")[1])["scene_token"])["name"] for t in tokens}


def test_data_generate_refuses_too_few_mini_scenes(tmp_path, capsys):
    # (the mini_dataroot fixture is written by `simeval data generate --version v1.0-mini`)
    assert main(["data", "generate", "--out", str(tmp_path / "few"), "--version", MINI_VERSION, "--scenes", "12"]) == 2
    assert "v1.0-mini needs at least 13 scenes" in capsys.readouterr().err


def test_mini_defaults_to_the_mini_splits_and_holds_out_scenes_for_selection(mini_dataroot):
    splits = version_splits(mini_dataroot, None)
    assert default_split(None, mini_dataroot, None) == splits.evaluation == "mini_val"
    assert version_splits(None, None).selection == "train_val"  # the embedded (trainval) dataset
    train, selection = zoo.training_sources(mini_dataroot, None)
    evaluation = zoo.open_source(mini_dataroot, None)
    assert (train.split, selection.split, evaluation.split) == ("mini_train_fit", "mini_train_heldout", "mini_val")
    assert train.version == selection.version == evaluation.version == MINI_VERSION
    parent = get_prediction_challenge_split("mini_train", str(mini_dataroot))
    assert sorted(train.tokens + selection.tokens) == sorted(parent)
    held = _scene_names(selection, selection.tokens)
    assert held == set(held_out_scenes("mini_train")) and len(held) == 2
    assert not held & _scene_names(train, train.tokens)
    assert not (held | _scene_names(train, train.tokens)) & _scene_names(evaluation, evaluation.tokens)
    assert len({train.fingerprint, selection.fingerprint, evaluation.fingerprint}) == 3
    assert set(HELD_OUT_SPLITS) == {splits.train, splits.selection}


@pytest.mark.parametrize("split", ["train", "train_val", "val"])
def test_a_split_the_mini_tables_lack_is_one_line(mini_dataroot, tmp_path, capsys, split):
    rc = main(["nuscenes", "--model", "cv", "--dataroot", str(mini_dataroot), "--split", split, "--open-loop-only",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "Traceback" not in err[0]
    assert f"split {split!r} is not in the v1.0-mini tables" in err[0] and "mini_train, mini_val" in err[0]


def test_cv_on_mini_val_equals_the_devkit(mini_dataroot, tmp_path):
    from test_cli_nuscenes import assert_equals_devkit

    out = tmp_path / "cv"
    assert main(["nuscenes", "--model", "cv", "--dataroot", str(mini_dataroot), "--limit", "20", "--open-loop-only",
                 "--out", str(out)]) == 0
    meta, results = read_metrics_json(out / "metrics.json")
    assert (meta["version"], meta["split"], meta["tokens"]) == (MINI_VERSION, "mini_val", 20)
    assert_equals_devkit(load_submission(out / "submission_cv.json"), zoo.open_source(mini_dataroot, None).helper,
                         results[0].devkit)


def test_train_on_mini_records_its_splits(mini_dataroot, capsys):
    assert main(["train", "--model", "text", "--dataroot", str(mini_dataroot)]) == 0
    out = capsys.readouterr().out
    assert "mini_train_fit / mini_train_heldout" in out
    folder = next(line.split()[-1] for line in out.splitlines() if line.startswith("checkpoint"))
    data = json.loads(open(f"{folder}/config.json").read())["data"]
    assert (data["version"], data["train_split"], data["selection_split"]) == (MINI_VERSION, "mini_train_fit",
                                                                               "mini_train_heldout")
    # the cached default checkpoint that `simeval nuscenes --model text` uses on these data
    assert str(zoo.ensure_trained("text", dataroot=mini_dataroot, progress=False)) == folder


def test_every_model_on_mini(mini_dataroot, tmp_path, capsys):
    out = tmp_path / "all"
    rc = main(["nuscenes", "--model", "all", "--dataroot", str(mini_dataroot), "--limit", "4", "--open-loop-only",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    meta, results = read_metrics_json(out / "metrics.json")
    assert meta["split"] == "mini_val" and {r.method for r in results} == set(names())


def test_show_and_stats_on_mini(mini_dataroot, tmp_path, capsys):
    png = tmp_path / "show.png"
    assert main(["show", "--model", "text", "--dataroot", str(mini_dataroot), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert main(["data", "stats", "--dataroot", str(mini_dataroot), "--limit", "4"]) == 0
    out = capsys.readouterr().out
    assert "(v1.0-mini), split mini_val" in out and "not in the tables" in out
