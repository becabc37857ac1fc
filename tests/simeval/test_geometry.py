from __future__ import annotations

import numpy as np
import pytest

from simeval.geometry import (
    REFINE_ABOVE_M,
    REFINE_AUTO_MAX_ITER,
    agent_to_world,
    bezier_fit_error,
    bezier_points,
    box_corners,
    fit_cubic_bezier,
    one_box_corners,
    resample_polyline,
    world_to_agent,
    wrap_angle,
    yaw_agent_to_world,
    yaw_world_to_agent,
)
from simeval.scene import Pose


@pytest.mark.parametrize("yaw", [0.0, 0.7, np.pi / 2, -2.5, np.pi])
def test_frame_round_trip(yaw):
    pose = Pose(120.0, -35.0, yaw)
    pts = np.random.default_rng(0).uniform(-50, 50, size=(20, 2))
    np.testing.assert_allclose(agent_to_world(world_to_agent(pts, pose), pose), pts, atol=1e-9)
    yaws = np.linspace(-3, 3, 7)
    back = yaw_agent_to_world(yaw_world_to_agent(yaws, pose), pose)
    np.testing.assert_allclose(wrap_angle(back - yaws), 0.0, atol=1e-12)  # the same heading (cos alone misses a sign)


def test_agent_frame_convention():
    # heading along world +x: a point ahead is +y, a point to the left is -x; the agent's own heading is pi/2
    pose = Pose(10.0, 5.0, 0.0)
    np.testing.assert_allclose(world_to_agent([[13.0, 5.0]], pose), [[0.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(world_to_agent([[10.0, 7.0]], pose), [[-2.0, 0.0]], atol=1e-12)
    assert yaw_world_to_agent(0.0, pose) == pytest.approx(np.pi / 2)


def test_matches_devkit_local_frame():
    from nuscenes.prediction.helper import convert_global_coords_to_local
    from pyquaternion import Quaternion

    yaw = 0.9
    q = Quaternion(axis=[0, 0, 1], angle=yaw)
    pts = np.random.default_rng(1).uniform(-30, 30, size=(12, 2))
    ref = convert_global_coords_to_local(pts, (3.0, 4.0, 0.0), tuple(q))
    np.testing.assert_allclose(world_to_agent(pts, Pose(3.0, 4.0, yaw)), ref, atol=1e-9)


def test_resample_every_metre():
    q = resample_polyline([[0, 0], [0, 10.5]])
    assert len(q) == 12
    np.testing.assert_allclose(np.diff(q[:, 1])[:-1], 1.0)
    np.testing.assert_allclose(q[-1], [0, 10.5])


@pytest.mark.parametrize(
    "ctrl",
    [
        [[0, 0], [1, 10], [-3, 20], [2, 30]],  # S-curve
        [[0, 0], [0, 3], [2, 4], [5, 4]],  # tight turn
        [[0, 0], [0, 60], [40, 60], [100, 100]],  # long
    ],
)
def test_fit_recovers_a_bezier_exactly(ctrl):
    ctrl = np.array(ctrl, dtype=float)
    pts = bezier_points(ctrl, 20001)
    fitted = fit_cubic_bezier(pts, refine=True)
    assert np.abs(fitted - ctrl).max() < 1e-6


def test_fit_arc_within_15cm():
    theta = np.linspace(0, 50 / 30, 200)  # 50 m of a radius-30 m arc
    arc = np.stack([30 * np.cos(theta) - 30, 30 * np.sin(theta)], axis=1)
    ctrl = fit_cubic_bezier(arc)
    max_err, mean_err = bezier_fit_error(arc, ctrl)
    assert max_err < 0.15 and mean_err < max_err
    np.testing.assert_allclose(ctrl[0], arc[0])
    np.testing.assert_allclose(ctrl[-1], arc[-1])
    assert bezier_fit_error(arc, fit_cubic_bezier(arc, refine=True))[0] < max_err


def _l_shaped_connector(straight_m: int, radius_m: float) -> np.ndarray:
    """A junction connector as the embedded map draws it: straight, a quarter circle, straight (1 m points)."""
    first = np.stack([np.zeros(straight_m + 1), np.arange(straight_m + 1.0)], 1)
    theta = np.linspace(0, np.pi / 2, 30)[1:]
    arc = np.stack([radius_m - radius_m * np.cos(theta), straight_m + radius_m * np.sin(theta)], 1)
    last = np.stack([radius_m + np.arange(1, straight_m + 1.0), np.full(straight_m, straight_m + radius_m)], 1)
    return np.vstack([first, arc, last])


@pytest.mark.parametrize("straight_m, radius_m", [(8, 10), (10, 8), (12, 6)])
def test_default_fit_refines_a_loosely_fitted_lane(straight_m, radius_m):
    # one cubic through straight - arc - straight: the closed form misses by 0.66-1.27 m, the refined fit by < 0.2 m
    lane = _l_shaped_connector(straight_m, radius_m)
    closed = fit_cubic_bezier(lane, refine=False)
    assert bezier_fit_error(lane, closed)[0] > 0.5
    default = fit_cubic_bezier(lane)
    np.testing.assert_array_equal(default, fit_cubic_bezier(lane, refine=True, max_iter=REFINE_AUTO_MAX_ITER))
    assert bezier_fit_error(lane, default)[0] < 0.2


def test_default_fit_keeps_the_closed_form_where_it_is_close():
    theta = np.linspace(0, 20 / 200, 60)  # 20 m of a radius-200 m arc: the closed form is within millimetres
    arc = np.stack([200 * np.cos(theta) - 200, 200 * np.sin(theta)], axis=1)
    closed = fit_cubic_bezier(arc, refine=False)
    assert bezier_fit_error(arc, closed)[0] < REFINE_ABOVE_M
    np.testing.assert_array_equal(fit_cubic_bezier(arc), closed)


@pytest.mark.parametrize(
    "pts",
    [
        [[0, 0], [0, 9]],  # 2 points
        [[0, 0], [0, 0.5], [0, 1.0]],  # very short
        [[0, 0], [0, 40], [0, 80]],  # straight
        np.stack([np.zeros(600), np.arange(600.0)], 1),  # very long
    ],
)
def test_fit_straight_and_degenerate(pts):
    pts = np.asarray(pts, dtype=float)
    ctrl = fit_cubic_bezier(pts)
    assert ctrl.shape == (4, 2)
    np.testing.assert_allclose(ctrl[:, 0], 0.0, atol=1e-9)
    assert bezier_fit_error(pts, ctrl)[0] < 1e-6


def test_two_point_lane_control_points_at_thirds():
    ctrl = fit_cubic_bezier([[0.0, 0.0], [3.0, 9.0]])
    np.testing.assert_allclose(ctrl, [[0, 0], [1, 3], [2, 6], [3, 9]])


@pytest.mark.parametrize("bad", [[[0, 0]], [[0, 0], [np.nan, 1]], np.zeros((3, 3))])
def test_fit_rejects_bad_lanes(bad):
    with pytest.raises(ValueError):
        fit_cubic_bezier(bad)


def test_a_repeated_fit_is_remembered_and_not_shared(monkeypatch):
    # a parked car's scenes repeat their lanes: the second fit of the same points is the first one's, not recomputed
    import simeval.geometry as geometry

    calls = []
    resample = geometry.resample_polyline
    monkeypatch.setattr(geometry, "resample_polyline", lambda *a, **k: calls.append(1) or resample(*a, **k))
    lane = _l_shaped_connector(9, 7.5)
    first = fit_cubic_bezier(lane)
    kept = first.copy()
    first[1] += 100.0  # the caller's copy: changing it changes nothing remembered
    again = fit_cubic_bezier(lane.copy())
    assert len(calls) == 1
    np.testing.assert_array_equal(again, fit_cubic_bezier(lane + 0.0))
    np.testing.assert_array_equal(again, kept)
    fit_cubic_bezier(lane, refine=False)  # other options are another fit
    fit_cubic_bezier(lane[:-1])  # and other points
    assert len(calls) == 3


def test_one_box_corners_are_box_corners_bit_for_bit():
    # the ego's box at every step of the light frame: its corners must be the broadcasting box_corners' own bits
    rng = np.random.default_rng(0)
    for xy, yaw, length, width in zip(rng.normal(0.0, 500.0, (500, 2)), rng.uniform(-4.0, 4.0, 500),
                                      rng.uniform(1.0, 20.0, 500), rng.uniform(0.5, 3.0, 500)):
        fast, general = one_box_corners(xy, float(yaw), float(length), float(width)), box_corners(xy, yaw, length, width)
        assert fast.shape == (4, 2) and fast.tobytes() == general.tobytes()
