"""Official trajectory sets everywhere: the files in SIMEVAL_HOME/trajectory_sets/ for --modes, --trajectory-set on
every command that loads a model, the set named in Table I, a set beside --checkpoint that must match, and the
restricted unpickler still refusing a crafted file."""
from __future__ import annotations

import json
import os
import pickle
from dataclasses import replace

import numpy as np
import pytest

import predictors.train as T
from predictors.trajectory_sets import load_official
from simeval.app import zoo
from simeval.app.cli import build_parser, main
from simeval.report import read_metrics_json
from conftest import tiny_training_profile

VERSION = "v1.0-trainval"
OFFICIAL_8_MODES = 23  # neither 64 nor the greedy cover's size, so the table's #Modes shows which set was used
OTHER_MODES = 17


def official_format_set(n: int, seed: int) -> list[list[list[float]]]:
    """n plausible 6 s futures (12 points at 2 Hz, agent frame, heading +y) as the official files hold them: a list
    of (12, 2) lists of floats."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, 13) / 2.0
    speed, yaw_rate = rng.uniform(0.0, 15.0, n), rng.normal(0.0, 0.15, n)
    heading = np.pi / 2 + yaw_rate[:, None] * t  # (n, 12)
    steps = np.stack([np.cos(heading), np.sin(heading)], -1) * (speed[:, None, None] * 0.5)  # (n, 12, 2)
    return np.cumsum(steps, axis=1).tolist()


@pytest.fixture(scope="module")
def official_home(tmp_path_factory, small_dataroot):
    """A SIMEVAL_HOME holding an official-format trajectory_sets/epsilon_8.pkl, the tiny training profile, a fresh
    predictor cache (so no test reuses a model loaded for another home) and the default `text` checkpoint of the
    small dataroot for --modes 64, trained there; yields (home, epsilon_8.pkl, another set's file, checkpoint)."""
    home = tmp_path_factory.mktemp("official-home")
    (home / "trajectory_sets").mkdir()
    eps8 = home / "trajectory_sets" / "epsilon_8.pkl"
    eps8.write_bytes(pickle.dumps(official_format_set(OFFICIAL_8_MODES, seed=8)))
    other = tmp_path_factory.mktemp("sets") / "other.pkl"
    other.write_bytes(pickle.dumps([np.asarray(t) for t in official_format_set(OTHER_MODES, seed=1)]))
    with pytest.MonkeyPatch.context() as m:
        m.setenv("SIMEVAL_HOME", str(home))
        m.setitem(T.PROFILES, "default", tiny_training_profile())
        m.setattr(zoo, "_LOADED", {})
        checkpoint = zoo.ensure_trained("text", dataroot=str(small_dataroot), modes=64, progress=False)
        yield home, eps8, other, checkpoint


def _one_line_error(capsys) -> str:
    """The error line on stderr (progress lines may precede it): exactly one, no traceback."""
    err = capsys.readouterr().err.strip().splitlines()
    assert [line for line in err if "error" in line] == err[-1:] and "Traceback" not in "\n".join(err), err
    return err[-1]


def test_modes_64_uses_the_official_file_and_table_i_says_so(official_home, small_dataroot, tmp_path, capsys):
    home, eps8, _, checkpoint = official_home
    official = load_official(eps8)
    config = json.loads((checkpoint / "config.json").read_text())  # trained on first use for the official set
    assert config["trajectory_set_sha"] == official.sha and config["num_modes"] == OFFICIAL_8_MODES
    assert official.sha in checkpoint.name and checkpoint.parent == home / "checkpoints"  # the folder key
    out = tmp_path / "run"
    rc = main(["nuscenes", "--model", "text", "--modes", "64", "--dataroot", str(small_dataroot), "--limit", "4",
               "--open-loop-only", "--out", str(out)])
    table = capsys.readouterr().out
    assert rc == 0
    row = next(line for line in table.splitlines() if line.startswith("text"))
    assert "official epsilon_8.pkl" in row and f" {OFFICIAL_8_MODES} " in row
    _, results = read_metrics_json(out / "metrics.json")
    assert (results[-1].trajectory_set, results[-1].modes, results[-1].checkpoint) == (
        "official epsilon_8.pkl", OFFICIAL_8_MODES, str(checkpoint))


def test_trajectory_set_file_on_nuscenes_and_show(official_home, small_dataroot, tmp_path, capsys, monkeypatch):
    _, _, other, _ = official_home
    out = tmp_path / "run"
    rc = main(["nuscenes", "--model", "text", "--trajectory-set", str(other), "--dataroot", str(small_dataroot),
               "--limit", "4", "--open-loop-only", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    _, results = read_metrics_json(out / "metrics.json")
    assert (results[-1].trajectory_set, results[-1].modes) == ("other.pkl", OTHER_MODES)  # the user's: its file
    table = capsys.readouterr().out
    assert " other.pkl " in table and "official other.pkl" not in table

    import simeval.app.commands.show as show

    drawn = []
    real_render = show.render_sample

    def recording_render(raster, scene, prediction, *args, **kwargs):
        drawn.append(len(prediction.probabilities))
        return real_render(raster, scene, prediction, *args, **kwargs)

    monkeypatch.setattr(show, "render_sample", recording_render)
    rc = main(["show", "--model", "text", "--trajectory-set", str(other), "--dataroot", str(small_dataroot),
               "--out", str(tmp_path / "show.png")])
    assert rc == 0 and drawn == [OTHER_MODES] and (tmp_path / "show.png").is_file()


@pytest.mark.parametrize("command", ["nuscenes", "highway", "replay", "show"])
def test_a_set_beside_the_checkpoint_must_be_its_own(official_home, small_dataroot, tmp_path, capsys, command):
    _, _, other, checkpoint = official_home
    argv = [command, "--model", "text", "--checkpoint", str(checkpoint), "--trajectory-set", str(other)]
    if command != "highway":
        argv += ["--dataroot", str(small_dataroot)]
    argv += {"nuscenes": ["--open-loop-only", "--limit", "2", "--out", str(tmp_path / "o")],
             "highway": ["--episodes", "1", "--baselines", "--out", str(tmp_path / "o")],
             "replay": ["--episodes", "1", "--baselines", "--out", str(tmp_path / "o")],
             "show": ["--out", str(tmp_path / "s.png")]}[command]
    assert main(argv) == 2
    line = _one_line_error(capsys)
    assert "official epsilon_8.pkl" in line and "other.pkl" in line and "official other" not in line  # both named
    assert f"{OFFICIAL_8_MODES} modes" in line and f"{OTHER_MODES} modes" in line


def test_modes_beside_the_checkpoint_must_select_its_set(official_home, small_dataroot, tmp_path, capsys):
    _, _, _, checkpoint = official_home
    assert main(["nuscenes", "--model", "text", "--checkpoint", str(checkpoint), "--modes", "415", "--dataroot",
                 str(small_dataroot), "--open-loop-only", "--limit", "2", "--out", str(tmp_path / "o")]) == 2
    line = _one_line_error(capsys)
    assert "official epsilon_8.pkl" in line and "greedy cover 4 m" in line  # no epsilon_4.pkl: the greedy cover
    assert main(["nuscenes", "--model", "text", "--checkpoint", str(checkpoint), "--modes", "64", "--dataroot",
                 str(small_dataroot), "--open-loop-only", "--limit", "2", "--out", str(tmp_path / "same")]) == 0


def test_the_set_reaches_the_closed_loop_episodes(official_home, small_dataroot):
    from simeval.app.commands import highway, replay

    _, eps8, other, checkpoint = official_home
    common = ["--model", "text", "--checkpoint", str(checkpoint), "--trajectory-set", str(eps8), "--episodes", "1"]
    specs = highway.specs_for(build_parser().parse_args(["highway", *common]))
    assert [(s.policy, s.request.trajectory_set) for s in specs] == [("text", str(eps8)), ("idm", None), ("cv", None)]
    assert specs[0].request.checkpoint == str(checkpoint)
    args = build_parser().parse_args(["replay", *common, "--dataroot", str(small_dataroot), "--version", VERSION])
    tokens = replay.episode_tokens(zoo.open_source(str(small_dataroot), VERSION, "val"), 1, 0)
    replay_specs = replay.specs_for(args, "val", tokens)
    assert [(s.policy, s.request.trajectory_set) for s in replay_specs] == [
        ("text", str(eps8)), ("log", None), ("lane-idm", None), ("cv", None)]
    for spec in (replace(specs[0], max_steps=10), replace(replay_specs[0], horizon_s=1.0)):
        assert spec.run()["error"] is None  # the episode loads the checkpoint for its own set
        wrong = replace(spec, request=replace(spec.request, trajectory_set=str(other))).run()["error"]  # and checks the set it is given
        assert "not the requested other.pkl" in wrong, wrong


@pytest.mark.parametrize("where", ["home", "option"])
def test_a_crafted_pickle_is_still_refused(where, small_dataroot, tmp_path, monkeypatch, capsys):
    marker = tmp_path / "pwned"

    class RunsCode:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    home = tmp_path / "home"
    (home / "trajectory_sets").mkdir(parents=True)
    evil = home / "trajectory_sets" / "epsilon_8.pkl" if where == "home" else tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps([RunsCode()]))
    monkeypatch.setenv("SIMEVAL_HOME", str(home))
    monkeypatch.setattr(zoo, "_LOADED", {})
    chosen = ["--modes", "64"] if where == "home" else ["--trajectory-set", str(evil)]
    assert main(["nuscenes", "--model", "text", *chosen, "--dataroot", str(small_dataroot), "--open-loop-only",
                 "--limit", "2", "--out", str(tmp_path / "o")]) == 2
    line = _one_line_error(capsys)
    assert "refusing to load posix.system" in line and str(evil) in line
    assert not marker.exists()
