"""An MTP model on the command line as a user runs it: `simeval train --decoder mtp`, then `simeval nuscenes`
(devkit-valid submission, metrics equal to the devkit's), `simeval show` and closed-loop replay with every
`--select` strategy, all loading the cached mtp checkpoint by `--decoder`."""
from __future__ import annotations

import json

import pytest

import predictors.train as T
from conftest import tiny_training_profile, trained_from_the_cli
from simeval.app.cli import main
from simeval.report import read_metrics_json
from simeval.submission import load_submission
from test_cli_nuscenes import assert_equals_devkit

VERSION = "v1.0-trainval"
M = 3


@pytest.fixture(scope="module")
def mtp_text(small_dataroot):
    """The cached default mtp text checkpoint (M = 3) of the session dataset, trained by `simeval train`."""
    with trained_from_the_cli(small_dataroot, ["--model", "text", "--decoder", "mtp", "--mtp-modes", str(M)]) as argv:
        yield argv


def test_nuscenes_open_loop_writes_a_devkit_valid_submission_with_devkit_metrics(mtp_text, val_source, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["nuscenes", *mtp_text, "--limit", "12", "--open-loop-only", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "training it now" not in captured.out  # the checkpoint `simeval train` left in the cache
    _, results = read_metrics_json(out / "metrics.json")
    text = results[-1]
    assert (text.method, text.modes, text.text) == ("text", M, True) and "MTP" in text.trajectory_set
    records = load_submission(out / "submission_text.json")  # each record passes the devkit's is_valid
    assert len(records) == 12 and all(len(r["probabilities"]) == M for r in records)
    assert_equals_devkit(records, val_source.helper, text.devkit)


def test_show_draws_the_mtp_modes(mtp_text, tmp_path, capsys):
    out = tmp_path / "show.png"
    assert main(["show", *mtp_text, "--index", "2", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000


def test_replay_drives_it_with_every_select_strategy(mtp_text, tmp_path, capsys):
    out = tmp_path / "replay"
    rc = main(["replay", *mtp_text, "--baselines", "--episodes", "2", "--horizon", "3", "--select", "argmax",
               "hysteresis", "expected", "safe", "--top-k", "2", "--workers", "1", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted({r["select"] for r in rows}) == ["argmax", "expected", "hysteresis", "safe"] and len(rows) == 8
    assert all(r["error"] is None and r["steps"] == 30 for r in rows)
    assert json.loads((out / "run.json").read_text())["decoder"] == "mtp"


@pytest.mark.parametrize("argv, message", [
    (["nuscenes", "--model", "cv", "--decoder", "mtp", "--open-loop-only"], "is not trained and has no decoder"),
    (["nuscenes", "--model", "text", "--decoder", "mtp", "--modes", "64"], "has no trajectory set"),
    (["highway", "--model", "text", "--mtp-modes", "3"], "--mtp-modes 3: needs --decoder mtp"),
    (["train", "--model", "text", "--decoder", "mtp", "--epsilon", "4"], "has no trajectory set"),
    (["train", "--model", "text", "--decoder", "mtp", "--mtp-modes", "0"], "must be at least 1"),
])
def test_bad_decoder_options_are_one_line_and_exit_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()  # progress lines first where data were opened
    assert message in err[-1] and sum("error" in line for line in err) == 1


def test_an_mtp_checkpoint_refuses_another_decoder(mtp_text, small_dataroot, tmp_path, capsys):
    from simeval.app.zoo import ensure_trained

    with pytest.MonkeyPatch.context() as m:
        m.setitem(T.PROFILES, "default", tiny_training_profile())
        folder = ensure_trained("text", small_dataroot, VERSION, decoder="mtp", mtp_modes=M, progress=False)
    rc = main(["show", "--model", "text", "--checkpoint", str(folder), "--decoder", "covernet", "--dataroot",
               str(small_dataroot), "--version", VERSION, "--out", str(tmp_path / "x.png")])
    assert rc == 2 and "checkpoint has the mtp decoder, not covernet" in capsys.readouterr().err
