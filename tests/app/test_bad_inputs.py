"""Bad input: one line naming the culprit, exit 2, no traceback, and earlier results byte-identical afterwards."""
from __future__ import annotations

import hashlib

import pytest

from simeval.app.cli import main


def _snapshot(folder):
    return {p.relative_to(folder): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "Traceback" not in "\n".join(err)
    assert all(w in err[-1] for w in words), err[-1]


@pytest.mark.parametrize("argv, words", [
    (["highway", "--seed", "-1", "--episodes", "1"], ("--seed", "-1")),
    (["nuscenes", "--model", "cv", "--device", "foo"], ("--device foo",)),
    (["nuscenes", "--model", "cv", "--device", "cuda"], ("--device cuda", "no CUDA")),
    (["train", "--model", "text", "--max-train", "-5"], ("--max-train", "-5")),
    (["nuscenes", "--model", "cv", "--limit", "0"], ("--limit",)),
    (["highway", "--model", "cv", "--checkpoint", "."], ("takes no checkpoint",)),
    (["highway", "--model", "oracle", "--episodes", "1"], ("ground-truth future",)),
    (["nuscenes", "--model", "no_such_module:make"], ("no_such_module",)),
    (["nuscenes", "--model", "cv", "--out", "/proc/simeval-test"], ("--out /proc/simeval-test", "cannot write")),
])
def test_bad_options_are_one_line_and_exit_2(argv, words, capsys, small_dataroot, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # default output folders land in the test's folder
    if argv[0] in ("nuscenes", "train") and "--dataroot" not in argv:
        argv = argv + ["--dataroot", str(small_dataroot)]
    assert main(argv) == 2
    _one_line_error(capsys, *words)


def test_a_rerun_into_an_out_with_results_is_refused_and_leaves_them(small_dataroot, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["nuscenes", "--model", "cv", "--dataroot", str(small_dataroot), "--limit", "5", "--open-loop-only",
            "--out", str(out)]
    assert main(args) == 0
    before = _snapshot(out)
    capsys.readouterr()
    assert main(args) == 2
    _one_line_error(capsys, "already holds results", "--overwrite")
    assert _snapshot(out) == before
    assert main(args + ["--overwrite"]) == 0 and (out / "metrics.json").is_file()


def test_a_failing_rerun_leaves_the_earlier_submission(small_dataroot, tmp_path, capsys, monkeypatch):
    (tmp_path / "failing_plugin.py").write_text(
        "from simeval.predictor import Predictor\n"
        "class Fails(Predictor):\n"
        "    def predict(self, scenes):\n"
        "        raise RuntimeError('model exploded')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("SIMEVAL_HOME", str(tmp_path / "home"))
    out = tmp_path / "run"
    base = ["nuscenes", "--dataroot", str(small_dataroot), "--limit", "5", "--open-loop-only", "--out", str(out)]
    assert main(base + ["--model", "cv"]) == 0
    (out / "submission_failing_plugin-Fails.json").write_text("[]\n")  # an earlier run of the same name
    before = _snapshot(out)
    capsys.readouterr()
    assert main(base + ["--model", "failing_plugin:Fails", "--overwrite"]) == 1  # unexpected: exit 1, with a log
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("simeval ")]
    assert len(err) == 1 and "model exploded" in err[0] and "--debug" in err[0]  # beside progress lines
    log = err[0].split("the traceback is in ")[1].split(";")[0]
    assert "Traceback" in open(log).read()
    assert {k: v for k, v in _snapshot(out).items() if not k.name.startswith(".")} == before


def test_data_generate_refuses_a_non_empty_folder(tmp_path, capsys):
    root = tmp_path / "nusc"
    (root / "v1.0-trainval").mkdir(parents=True)
    (root / "v1.0-trainval" / "scene.json").write_text("[my data]")
    assert main(["data", "generate", "--out", str(root), "--scenes", "3"]) == 2
    _one_line_error(capsys, "not empty", "--overwrite")
    assert (root / "v1.0-trainval" / "scene.json").read_text() == "[my data]"


def test_highway_exits_1_when_episodes_fail_and_resume_reports_damaged_lines(tmp_path, capsys):
    out = tmp_path / "hw"
    args = ["highway", "--model", "cv", "--episodes", "1", "--workers", "1", "--out", str(out)]
    assert main(args) == 0
    rows = (out / "episodes.jsonl").read_text().splitlines()
    (out / "episodes.jsonl").write_text(rows[0] + "\n[1, 2]\n{torn\n" + "\n".join(rows[1:]) + "\n")
    capsys.readouterr()
    assert main(args + ["--resume"]) == 0
    err = capsys.readouterr().err
    assert "skipped 2 damaged line(s) (line 2, 3)" in err
    assert len((out / "episodes.jsonl").read_text().splitlines()) == len(rows)
