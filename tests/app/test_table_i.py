"""Table I runs of `simeval nuscenes`: the physics baselines above a single model, the paper's rows and figures
(--compare-paper), checkpoints of a sweep in --checkpoint-dir, and the paper profile's note that it needs a GPU."""
from __future__ import annotations


import predictors.train as T
from conftest import tiny_training_profile
from simeval.app.cli import main
from simeval.app.table_i import BASELINES, PAPER_MODES, PAPER_ROWS, profile_rows, single_rows
from simeval.predictor import names
from simeval.report import read_metrics_json


def _run(argv, capsys):
    rc = main(["nuscenes", *argv, "--open-loop-only"])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def test_the_paper_profile_defines_the_paper_rows():
    trained = [row for row in PAPER_ROWS if row.trained]
    assert [row.model for row in PAPER_ROWS[:2]] == ["cv", "oracle"] and len(trained) == 21
    assert {row.label for row in trained} == {"CoverNet", "ResNet-50", "ResNet-152", "BEiT-B", "DistilBERT-discr",
                                              "DistilBERT", "BEiT-B-DistilBERT"}
    assert all(row.modes in PAPER_MODES and len(row.paper) == 7 for row in trained)
    assert len({row.slug for row in PAPER_ROWS}) == len(PAPER_ROWS)
    beit_415 = next(row for row in trained if row.label == "BEiT-B" and row.modes == 415)
    assert beit_415.slug == "beit-b-415" and beit_415.paper[1] == 1.98  # minADE_5 as printed in the paper
    covernet = [row for row in trained if row.label == "CoverNet"]
    assert all(row.head == "covernet" and row.paper[3] is None for row in covernet)  # MissRate_1: N/A in the paper
    assert profile_rows("paper", names()) == list(PAPER_ROWS)
    assert [row.model for row in profile_rows("default", names())] == names()


def test_single_model_rows():
    assert [row.model for row in single_rows("text")] == ["cv", "oracle", "text"]
    assert [row.model for row in single_rows("oracle")] == ["cv", "oracle"]
    assert [row.model for row in single_rows("text", with_baselines=False)] == ["text"]


def test_the_baselines_print_above_a_single_model_with_the_papers_figures(small_dataroot, tmp_path, capsys):
    common = ["--dataroot", str(small_dataroot), "--limit", "12", "--overwrite"]
    rc, out, _ = _run(["--model", "lane-cv", "--out", str(tmp_path / "a"), "--compare-paper", *common], capsys)
    assert rc == 0
    _, results = read_metrics_json(tmp_path / "a" / "metrics.json")
    assert [r.method for r in results] == ["cv", "oracle", "lane-cv"]
    table, comparison = out.split("Ours and the paper's Table I")
    assert [line.split()[0] for line in table.splitlines()[3:6]] == ["cv", "oracle", "lane-cv"]
    assert "Seconds" in table.splitlines()[1]
    rows = comparison.splitlines()
    cv_paper = rows[rows.index(next(r for r in rows if r.startswith("cv "))) + 1].split()
    assert cv_paper[:3] == ["the", "paper", "-"] and cv_paper[3:10] == ["4.61", "4.61", "4.61", "0.91", "0.91", "0.91", "11.21"]
    assert sum("the paper" in r for r in rows) == len(BASELINES)  # lane-cv is not in the paper
    rc, _, _ = _run(["--model", "lane-cv", "--out", str(tmp_path / "b"), "--no-baselines", *common], capsys)
    assert rc == 0 and [r.method for r in read_metrics_json(tmp_path / "b" / "metrics.json")[1]] == ["lane-cv"]


def test_checkpoint_dir_trains_a_row_there_once(small_dataroot, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(T.PROFILES, "default", tiny_training_profile(epochs=1, max_train=8, max_val=8))
    ckpts = tmp_path / "ckpts"
    argv = ["--model", "text", "--no-baselines", "--checkpoint-dir", str(ckpts), "--dataroot", str(small_dataroot),
            "--limit", "6", "--overwrite"]
    rc, first, _ = _run([*argv, "--out", str(tmp_path / "1")], capsys)
    assert rc == 0 and "training text (text, default profile) there now" in first
    assert T.is_finished(ckpts / "text")
    rc, second, _ = _run([*argv, "--out", str(tmp_path / "2")], capsys)
    assert rc == 0 and "training" not in second  # loaded from the folder as it is
    (one,), (two,) = (read_metrics_json(tmp_path / d / "metrics.json")[1] for d in ("1", "2"))
    assert one.checkpoint == two.checkpoint == str(ckpts / "text") and one.metrics == two.metrics


def test_the_paper_profile_says_it_is_for_a_gpu_then_needs_local_weights(small_dataroot, tmp_path, capsys,
                                                                         monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    rc, _, err = _run(["--model", "text", "--profile", "paper", "--no-baselines", "--dataroot", str(small_dataroot),
                       "--limit", "4", "--out", str(tmp_path / "p")], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    note = next(i for i, line in enumerate(lines) if "meant for a GPU" in line)
    assert lines[-1].startswith("simeval nuscenes: error: weights for 'distilbert-base-uncased' not found")
    assert note < len(lines) - 1 and "Traceback" not in err
