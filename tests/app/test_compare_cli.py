"""`simeval compare RUN...` on small real runs: rule-based predictors open loop (simeval nuscenes) and closed loop
(simeval replay with a short horizon, simeval highway with one episode each), then bad input."""
from __future__ import annotations

import contextlib
import csv
import io
import json

import numpy as np
import pytest
from scipy.stats import kendalltau, spearmanr

from simeval.app.cli import main
from simeval.report import read_metrics_json, read_samples_csv

VERSION = "v1.0-trainval"


def _quiet(argv: list[str]) -> int:
    with contextlib.redirect_stdout(io.StringIO()):
        return main(argv)


@pytest.fixture(scope="module")
def runs(small_dataroot, tmp_path_factory):
    """Open-loop runs of cv, oracle, lane-cv (one run), lane-idm and log (one each); a replay run of those five
    (3 episodes of 2 s); a highway run of lane-cv, lane-idm and cv (1 episode each)."""
    root = tmp_path_factory.mktemp("compare")
    data = ["--dataroot", str(small_dataroot), "--version", VERSION]
    for model, extra in (("lane-cv", []), ("lane-idm", ["--no-baselines"]), ("log", ["--no-baselines"])):
        assert _quiet(["nuscenes", "--model", model, *data, "--limit", "12", "--open-loop-only", *extra,
                       "--out", str(root / f"open-{model}")]) == 0
    assert _quiet(["replay", "--model", "lane-cv", "--baselines", "lane-idm", "cv", "log", "oracle", *data,
                   "--episodes", "3", "--horizon", "2", "--backend", "local", "--out", str(root / "replay")]) == 0
    assert _quiet(["highway", "--model", "lane-cv", "--baselines", "lane-idm", "cv", "--episodes", "1",
                   "--backend", "local", "--out", str(root / "highway")]) == 0
    return root


def _open_runs(root) -> list[str]:
    return [str(root / f"open-{m}") for m in ("lane-cv", "lane-idm", "log")]


def _expected(root, env_folder: str, metric: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The compared predictors, their metric means and scores, read from the run files directly."""
    means = {}
    for folder in _open_runs(root):
        for result in read_metrics_json(f"{folder}/metrics.json")[1]:
            means[result.method] = read_samples_csv(f"{folder}/{result.samples_file}")[1][metric].mean()
    scores: dict[str, list[float]] = {}
    for line in (root / env_folder / "episodes.jsonl").read_text().splitlines():
        row = json.loads(line)
        scores.setdefault(row["policy"], []).append(row["score"])
    names = sorted(means.keys() & scores.keys())
    return names, np.array([means[n] for n in names]), np.array([np.mean(scores[n]) for n in names])


def test_compare_prints_and_writes_the_rank_statistics_of_both_environments(runs, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", *_open_runs(runs), str(runs / "replay"), str(runs / "highway"), "--bootstrap", "200",
                 "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "Kendall tau [95% CI]" in stdout and "nuscenes-replay" in stdout and "highway-fast-v0" in stdout
    result = json.loads((out / "compare.json").read_text())
    assert result["predictors"] == {"nuscenes-replay": ["cv", "lane-cv", "lane-idm", "log", "oracle"],
                                    "highway-fast-v0": ["cv", "lane-cv", "lane-idm"]}
    by = {(c["environment"], c["metric"]): c for c in result["correlations"]}
    assert len(by) == 2 * 9  # minADE_1/5/10, minFDE_1/5/10, MissRate_1/5/10 in each environment
    for env, folder in (("nuscenes-replay", "replay"), ("highway-fast-v0", "highway")):
        names, means, scores = _expected(runs, folder, "minADE_5")
        c = by[(env, "minADE_5")]
        assert c["predictors"] == names and c["metric_means"] == pytest.approx(means) and c["scores"] == pytest.approx(scores)
        assert c["tau"] == pytest.approx(kendalltau(means, scores).statistic)  # of the score itself, not -score
        assert c["rho"] == pytest.approx(spearmanr(means, scores).statistic)
        assert c["exact"] and c["permutations"] == {5: 120, 3: 6}[len(names)]
        assert c["tau_ci95"][0] <= c["tau"] <= c["tau_ci95"][1]
        sign = ("no direction" if c["tau"] == 0 else
                f"lower minADE_5 goes with a {'higher' if c['tau'] < 0 else 'lower'} score")
        assert c["sign"] == sign and sign in stdout
    assert by[("highway-fast-v0", "minADE_5")]["verdict"].startswith("cannot decide: 3 predictors")
    assert "cannot decide: 3 predictors" in stdout
    assert "not compared (only one side has them): idm" not in stdout  # no idm in these runs
    with open(out / "compare.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 18 and float(rows[0]["tau"]) == pytest.approx(result["correlations"][0]["tau"])


def test_an_environment_with_too_few_predictors_is_skipped_and_said_so(runs, tmp_path, capsys):
    """Without cv, highway has 2 predictors in common and replay 4: replay is compared, highway named as skipped."""
    out = tmp_path / "cmp"
    assert main(["compare", *_open_runs(runs), str(runs / "replay"), str(runs / "highway"), "--exclude", "cv",
                 "--bootstrap", "50", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    result = json.loads((out / "compare.json").read_text())
    assert set(result["predictors"]) == {"nuscenes-replay"}
    assert {c["environment"] for c in result["correlations"]} == {"nuscenes-replay"}
    assert result["skipped"] == {"highway-fast-v0": "2 predictor(s) in both the open- and the closed-loop runs "
                                                    "(only lane-cv, lane-idm); a rank correlation needs at least 3"}
    assert "highway-fast-v0: not compared: 2 predictor(s)" in stdout


def test_the_same_seed_writes_the_same_intervals_and_metrics_narrow_it(runs, tmp_path):
    argv = ["compare", *_open_runs(runs), str(runs / "replay"), "--bootstrap", "100", "--metrics", "minADE_5",
            "MissRate_5"]
    assert _quiet([*argv, "--out", str(tmp_path / "a")]) == 0
    assert _quiet([*argv, "--out", str(tmp_path / "b")]) == 0
    a, b = ((tmp_path / d / "compare.csv").read_text() for d in "ab")
    assert a == b and [r["metric"] for r in csv.DictReader(io.StringIO(a))] == ["minADE_5", "MissRate_5"]
    assert _quiet([*argv, "--out", str(tmp_path / "a")]) == 2  # results there: --overwrite replaces them
    assert _quiet([*argv, "--out", str(tmp_path / "a"), "--overwrite", "--seed", "3"]) == 0


@pytest.mark.parametrize("case, message", [
    ("missing", "no such folder"),
    ("file", "not a folder"),
    ("empty", "not a run"),
    ("open only", "needs a closed-loop run"),
    ("too few", "a rank correlation needs at least 3"),
    ("none common", "0 predictor(s) in both"),
    ("same name", "--rename"),
    ("unknown metric", "--metrics minADE_7"),
    ("bootstrap 0", "--bootstrap 0"),
    ("old run", "has no per-sample file"),
])
def test_bad_input_is_one_line_and_exit_2(runs, tmp_path, capsys, case, message):
    (tmp_path / "file").write_text("x")
    (tmp_path / "empty").mkdir()
    opened, replay, highway = _open_runs(runs), str(runs / "replay"), str(runs / "highway")
    old = tmp_path / "old"  # a run of simeval nuscenes from before the per-sample files
    old.mkdir()
    metrics = json.loads((runs / "open-lane-cv" / "metrics.json").read_text())
    for model in metrics["models"]:
        del model["samples_file"]
    (old / "metrics.json").write_text(json.dumps(metrics))
    argv = {
        "missing": [str(tmp_path / "nope"), replay],
        "file": [str(tmp_path / "file"), replay],
        "empty": [*opened, str(tmp_path / "empty")],
        "open only": opened,
        "too few": [*opened, highway, "--exclude", "cv"],
        "none common": [opened[2], highway],
        # lane-idm renamed cv: a second cv whose values differ from the first's
        "same name": [*opened, replay, "--rename", opened[1], "lane-idm", "cv"],
        "unknown metric": [*opened, replay, "--metrics", "minADE_7"],
        "bootstrap 0": [*opened, replay, "--bootstrap", "0"],
        "old run": [str(old), replay],
    }[case]
    assert main(["compare", *argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err
    assert not (tmp_path / "out" / "compare.json").exists()


def test_rename_tells_predictors_apart_in_a_run_or_under_a_folder(runs, tmp_path):
    opened, replay = _open_runs(runs), str(runs / "replay")
    assert _quiet(["compare", *opened, replay, "--rename", str(runs), "lane-cv", "lc", "--bootstrap", "50",
                   "--out", str(tmp_path / "all")]) == 0  # every run under the folder: still the same five
    result = json.loads((tmp_path / "all" / "compare.json").read_text())
    assert result["predictors"]["nuscenes-replay"] == ["cv", "lane-idm", "lc", "log", "oracle"]
    assert _quiet(["compare", *opened, replay, "--rename", replay, "lane-cv", "lc", "--bootstrap", "50",
                   "--out", str(tmp_path / "one")]) == 0  # the replay run only: lane-cv and lc are two predictors
    result = json.loads((tmp_path / "one" / "compare.json").read_text())
    assert result["predictors"]["nuscenes-replay"] == ["cv", "lane-idm", "log", "oracle"]
    assert result["unmatched"]["nuscenes-replay"] == ["lane-cv", "lc"]
    assert _quiet(["compare", *opened, replay, "--rename", str(tmp_path), "lane-cv", "lc"]) == 2  # not a run's folder


def test_the_table_names_the_monte_carlo_pairings_not_an_exact_environments_count():
    """One environment's 3 predictors are enumerated (3! = 6 pairings), the other's 9 sampled: the note must give
    the sampled count, not the first correlation's 6."""
    from simeval.app.comparison import Comparison, comparison_table
    from simeval.compare import correlate

    rng = np.random.default_rng(0)
    small = correlate("minADE_5", "a", ["p0", "p1", "p2"], rng.random((3, 4)), rng.random((3, 2)), bootstrap=5)
    names = [f"p{i}" for i in range(9)]
    large = correlate("minADE_5", "b", names, rng.random((9, 4)), rng.random((9, 2)), bootstrap=5, permutations=300)
    table = comparison_table(Comparison((small, large), {"a": small.predictors, "b": large.predictors}, {}))
    assert small.permutations == 6 and not large.exact
    assert "else 300 seeded random pairings" in table
