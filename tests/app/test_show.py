"""`simeval show`: the picture of one sample (raster, ground truth, top-5 modes, prompt)."""
from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest

from simeval.predictor import Prediction
from simeval.app.commands.show import FIGURE_DPI, FIGURE_SIZE_IN, pick_token, render_sample
from simeval.errors import UserError
from simeval.scene import Pose, Scene, TargetAgent

EXPECTED_HW = (int(FIGURE_SIZE_IN[1] * FIGURE_DPI), int(FIGURE_SIZE_IN[0] * FIGURE_DPI))  # (800, 1600)


def test_render_sample_writes_png_of_expected_size(tmp_path):
    future = np.stack([np.zeros(12), np.arange(1, 13) * 2.0], axis=1)
    scene = Scene(target=TargetAgent("vehicle.car", 4.0, 0.0, 0.0, 4.5, 1.9), pose=Pose(10.0, 20.0, 0.3), future_xy=future)
    rng = np.random.default_rng(0)
    traj = future[None] + rng.normal(0, 1, size=(8, 12, 2)).cumsum(axis=1)
    prob = rng.random(8)
    raster = np.full((500, 500, 3), 255, np.uint8)
    raster[200:500, 200:300] = (200, 200, 200)
    path = render_sample(raster, scene, Prediction(traj, prob / prob.sum()), "Task:\n" + "x " * 400, tmp_path / "s.png")
    img = mpimg.imread(path)
    assert img.shape[:2] == EXPECTED_HW
    assert img[..., :3].std() > 0.05  # something is drawn


def test_pick_token_errors():
    tokens = ["i1_s1", "i2_s2"]
    assert pick_token(tokens, 1, None) == "i2_s2"
    assert pick_token(tokens, 0, "i1_s1") == "i1_s1"
    with pytest.raises(UserError, match="--index 2"):
        pick_token(tokens, 2, None)
    with pytest.raises(UserError, match="--token nope"):
        pick_token(tokens, None, "nope")


def test_show_command_on_generated_data(small_dataroot, tmp_path, capsys):
    from simeval.app.cli import main

    out = tmp_path / "pic.png"
    rc = main(["show", "--model", "cv", "--dataroot", str(small_dataroot), "--index", "3", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert mpimg.imread(out).shape[:2] == EXPECTED_HW


@pytest.mark.parametrize("argv, message", [(["--index", "100000"], "--index 100000"),
                                           (["--token", "abc_def"], "--token abc_def"),
                                           (["--out", "pic.jpg"], "PNG")])
def test_show_bad_input_exit_2(small_dataroot, tmp_path, capsys, argv, message):
    from simeval.app.cli import main

    rc = main(["show", "--model", "cv", "--dataroot", str(small_dataroot), *argv])
    assert rc == 2 and message in capsys.readouterr().err.strip().splitlines()[-1]
