"""`simeval show`: the picture of one sample (raster, ground truth, top-5 modes, prompt)."""
from __future__ import annotations

import matplotlib.colors
import matplotlib.image as mpimg
import numpy as np
import pytest

from simeval.predictor import Prediction
from simeval.app.commands.show import (_MODE_COLOURS, _TRUTH_COLOUR, FIGURE_DPI, FIGURE_SIZE_IN, TOP_MODES, pick_token,
                                       raster_extent, render_sample)
from simeval.errors import UserError
from simeval.scene import Pose, Scene, TargetAgent

EXPECTED_HW = (int(FIGURE_SIZE_IN[1] * FIGURE_DPI), int(FIGURE_SIZE_IN[0] * FIGURE_DPI))  # (800, 1600)


_BACKGROUND = (64, 128, 191)  # a raster colour none of the drawn trajectories uses


def _rgb(colour: str) -> np.ndarray:
    return np.array(matplotlib.colors.to_rgb(colour))


def _raster_box(img: np.ndarray) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) pixel rows / columns of the raster panel of a render of a _BACKGROUND raster."""
    rows, cols = np.nonzero((np.abs(img[..., :3] - np.array(_BACKGROUND) / 255) < 0.01).all(axis=-1))
    return rows.min(), rows.max(), cols.min(), cols.max()


def _pixel(box, xy) -> tuple[int, int]:
    """(row, col) in the PNG of an agent-frame point, from the raster panel's box and the raster's extent."""
    top, bottom, left, right = box
    x0, x1, y0, y1 = raster_extent()
    return (int(round(top + (y1 - xy[1]) / (y1 - y0) * (bottom - top + 1))),
            int(round(left + (xy[0] - x0) / (x1 - x0) * (right - left + 1))))


def _colour_near(img: np.ndarray, rc, colour, radius: int = 3, tol: float = 0.1) -> bool:
    r, c = rc
    window = img[r - radius:r + radius + 1, c - radius:c + radius + 1, :3]
    return bool((np.abs(window - colour) < tol).all(axis=-1).any())


def _render(tmp_path, name, prediction, future=None):
    scene = Scene(target=TargetAgent("vehicle.car", 4.0, 0.0, 0.0, 4.5, 1.9), pose=Pose(10.0, 20.0, 0.3),
                  future_xy=future)
    raster = np.empty((500, 500, 3), np.uint8)
    raster[:] = _BACKGROUND
    return mpimg.imread(render_sample(raster, scene, prediction, "Task:\n" + "x " * 400, tmp_path / name))


# 8 modes, vertical lines 5 m apart in the upper part of the raster (away from the legend, lower right)
_XS = -22.0 + 5.0 * np.arange(8)
_YS = np.linspace(14.0, 36.0, 12)
_PROBS = np.array([0.05, 0.2, 0.01, 0.16, 0.3, 0.02, 0.12, 0.14])  # by probability: 4, 1, 3, 7, 6 | 0, 5, 2


def test_render_sample_draws_the_top_modes_and_the_truth_where_they_are(tmp_path):
    trajs = np.stack([np.stack([np.full(12, x), _YS], axis=1) for x in _XS])
    future = np.stack([np.full(12, 20.0), _YS], axis=1)
    img = _render(tmp_path, "s.png", Prediction(trajs, _PROBS), future)
    assert img.shape[:2] == EXPECTED_HW
    box = _raster_box(img)
    assert box[1] - box[0] > 400 and abs((box[1] - box[0]) - (box[3] - box[2])) <= 2  # 50 m x 50 m: square
    ranked = [4, 1, 3, 7, 6, 0, 5, 2]
    truth = _rgb(_TRUTH_COLOUR)
    for rank, k in enumerate(ranked):
        points = [_pixel(box, (_XS[k], y)) for y in _YS]
        if rank < TOP_MODES:  # drawn in the colour of its rank, at every one of its 12 points
            assert all(_colour_near(img, rc, _rgb(_MODE_COLOURS[rank])) for rc in points), (rank, k)
        else:  # not drawn: the raster shows through, no trajectory colour near its points
            for rc in points:
                assert _colour_near(img, rc, np.array(_BACKGROUND) / 255, radius=0, tol=0.01), (rank, k)
                assert not any(_colour_near(img, rc, _rgb(c)) for c in _MODE_COLOURS + [_TRUTH_COLOUR]), (rank, k)
    assert all(_colour_near(img, _pixel(box, p), truth) for p in future)
    # without a ground truth and with one mode: only that mode is drawn, only at its own place
    alone = _render(tmp_path, "alone.png", Prediction(trajs[2:3], np.ones(1)))
    assert _raster_box(alone) == box
    assert all(_colour_near(alone, _pixel(box, (_XS[2], y)), _rgb(_MODE_COLOURS[0])) for y in _YS)
    assert not any(_colour_near(alone, _pixel(box, p), truth) for p in future)
    assert not any(_colour_near(alone, _pixel(box, (_XS[4], y)), _rgb(_MODE_COLOURS[0])) for y in _YS)


def test_pick_token_errors():
    tokens = ["i1_s1", "i2_s2"]
    assert pick_token(tokens, 1, None) == "i2_s2"
    assert pick_token(tokens, 0, "i1_s1") == "i1_s1"
    with pytest.raises(UserError, match="--index 2"):
        pick_token(tokens, 2, None)
    with pytest.raises(UserError, match="--token nope"):
        pick_token(tokens, None, "nope")


def test_show_command_on_generated_data(small_dataroot, val_source, tmp_path, capsys):
    from simeval.app.cli import main
    from simeval.predictor import make

    out = tmp_path / "pic.png"
    rc = main(["show", "--model", "cv", "--dataroot", str(small_dataroot), "--index", "3", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    img = mpimg.imread(out)
    assert img.shape[:2] == EXPECTED_HW
    # the val split's 4th sample, with its cv prediction drawn as mode 1 where cv puts it (the panel's place on the
    # page does not depend on what is drawn: take it from a render of a plain raster)
    scene = val_source.scene(val_source.tokens[3])
    (cv,) = make("cv").predict([scene])
    box = _raster_box(_render(tmp_path, "box.png", Prediction(np.zeros((1, 12, 2)), np.ones(1))))
    x0, x1, y0, y1 = raster_extent()
    inside = [p for p in cv.trajectories[0] if x0 + 2 < p[0] < x1 - 2 and y0 + 2 < p[1] < y1 - 2]
    assert len(inside) >= 6, "the test needs a sample whose cv trajectory stays on the raster"
    assert all(_colour_near(img, _pixel(box, p), _rgb(_MODE_COLOURS[0])) for p in inside)


@pytest.mark.parametrize("argv, message", [(["--index", "100000"], "--index 100000"),
                                           (["--token", "abc_def"], "--token abc_def"),
                                           (["--out", "pic.jpg"], "PNG")])
def test_show_bad_input_exit_2(small_dataroot, tmp_path, capsys, argv, message):
    from simeval.app.cli import main

    rc = main(["show", "--model", "cv", "--dataroot", str(small_dataroot), *argv])
    assert rc == 2 and message in capsys.readouterr().err.strip().splitlines()[-1]
