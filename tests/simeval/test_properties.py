"""Properties of simeval.geometry on generated inputs (hypothesis): frame transforms, yaw wrapping, Bézier fits."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simeval.geometry import (agent_to_world, bezier_fit_error, bezier_points, fit_cubic_bezier, world_to_agent,
                              wrap_angle, yaw_agent_to_world, yaw_world_to_agent)
from simeval.scene import Pose

# database=None: no .hypothesis/ folder in the working tree
FAST = settings(max_examples=60, deadline=None, database=None, derandomize=True)  # fixed examples: CI never fails by chance
SLOW = settings(max_examples=25, deadline=None, database=None, derandomize=True)  # the Levenberg-Marquardt fits

# world coordinates up to 1e6 m (UTM-sized), headings over ten turns either way
coords = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
yaws = st.floats(-20 * np.pi, 20 * np.pi, allow_nan=False, allow_infinity=False)
poses = st.builds(Pose, coords, coords, yaws)
angles = st.floats(-np.pi, np.pi, allow_nan=False, allow_infinity=False)


@st.composite
def world_points(draw, min_size=1, max_size=20, scale=1e6):
    n = draw(st.integers(min_size, max_size))
    xy = draw(st.lists(st.tuples(st.floats(-scale, scale), st.floats(-scale, scale)), min_size=n, max_size=n))
    return np.array(xy, dtype=np.float64)


def _tol(*arrays) -> float:
    """Absolute tolerance for float64 arithmetic on numbers as large as the ones given (a few ulps of the largest)."""
    return 1e-9 + 1e-14 * max(float(np.abs(np.asarray(a, dtype=np.float64)).max()) for a in arrays)


def _rotate(xy, theta: float, centre=(0.0, 0.0)) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    rel = np.asarray(xy, dtype=np.float64) - centre
    return rel @ np.array([[c, -s], [s, c]]).T + centre


# ------------------------------------------------------------------------------------------ frames


@FAST
@given(poses, world_points())
def test_world_agent_round_trip(pose, pts):
    scale = (pts, [pose.x_m, pose.y_m])
    np.testing.assert_allclose(agent_to_world(world_to_agent(pts, pose), pose), pts, rtol=0, atol=_tol(*scale))
    local = pts - (pose.x_m, pose.y_m)  # agent-frame points of the same size
    np.testing.assert_allclose(world_to_agent(agent_to_world(local, pose), pose), local, rtol=0, atol=_tol(*scale))


@FAST
@given(poses, st.lists(yaws, min_size=1, max_size=20))
def test_yaw_round_trip_modulo_two_pi(pose, headings):
    headings = np.array(headings)
    agent = yaw_world_to_agent(headings, pose)
    back = yaw_agent_to_world(agent, pose)
    assert np.all((agent > -np.pi) & (agent <= np.pi)) and np.all((back > -np.pi) & (back <= np.pi))
    tol = 1e-12 + 1e-14 * (np.abs(headings).max() + abs(pose.yaw_rad))
    assert np.abs(wrap_angle(back - headings)).max() <= tol
    # and the agent-frame heading is the world heading turned by pi/2 - yaw, modulo 2 pi
    assert np.abs(wrap_angle(agent - (headings + np.pi / 2 - pose.yaw_rad))).max() <= tol


@FAST
@given(poses)
def test_the_target_is_at_the_origin_heading_pi_over_2(pose):
    assert world_to_agent([pose.x_m, pose.y_m], pose).tolist() == [0.0, 0.0]
    assert abs(wrap_angle(yaw_world_to_agent(pose.yaw_rad, pose) - np.pi / 2)) <= 1e-14 * (1 + abs(pose.yaw_rad))
    # a point ahead along the heading is on +y, a point on its left on -x
    d = 7.5
    ahead = [pose.x_m + d * np.cos(pose.yaw_rad), pose.y_m + d * np.sin(pose.yaw_rad)]
    left = [pose.x_m - d * np.sin(pose.yaw_rad), pose.y_m + d * np.cos(pose.yaw_rad)]
    tol = _tol([pose.x_m, pose.y_m])
    np.testing.assert_allclose(world_to_agent(ahead, pose), [0.0, d], rtol=0, atol=tol)
    np.testing.assert_allclose(world_to_agent(left, pose), [-d, 0.0], rtol=0, atol=tol)


@FAST
@given(poses, world_points(min_size=2), angles, st.tuples(coords, coords), st.tuples(coords, coords))
def test_frame_transform_is_a_rigid_motion(pose, pts, theta, centre, shift):
    agent = world_to_agent(pts, pose)
    tol = _tol(pts, [pose.x_m, pose.y_m], centre, shift)
    # distances are preserved
    d_world = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    d_agent = np.linalg.norm(agent[:, None] - agent[None], axis=-1)
    np.testing.assert_allclose(d_agent, d_world, rtol=0, atol=4 * tol)
    # rotating (about any centre) and shifting the world and the pose together leaves the agent frame unchanged
    moved_pts = _rotate(pts, theta, centre) + shift
    x, y = _rotate([pose.x_m, pose.y_m], theta, centre) + shift
    moved_pose = Pose(float(x), float(y), pose.yaw_rad + theta)
    np.testing.assert_allclose(world_to_agent(moved_pts, moved_pose), agent, rtol=0, atol=8 * tol)
    moved_yaw = yaw_world_to_agent(1.0 + theta, moved_pose)
    assert abs(wrap_angle(moved_yaw - yaw_world_to_agent(1.0, pose))) <= 1e-12 + 1e-14 * abs(pose.yaw_rad)


# ------------------------------------------------------------------------------------------ Bézier lanes


@st.composite
def polylines(draw, max_points=40):
    """A lane-like polyline: 2..max_points points, segments 0.6..25 m, gentle turns, under 500 m long."""
    n = draw(st.integers(2, max_points))
    seg = np.array(draw(st.lists(st.floats(0.6, 25.0), min_size=n - 1, max_size=n - 1)))
    seg = seg * min(1.0, 480.0 / seg.sum())  # under 500 m in all (and every segment still > 0.5 m)
    turn = np.array(draw(st.lists(st.floats(-0.35, 0.35), min_size=n - 1, max_size=n - 1)))
    heading = draw(angles) + np.cumsum(turn)
    start = np.array([draw(st.floats(-5e3, 5e3)), draw(st.floats(-5e3, 5e3))])
    steps = seg[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    return np.vstack([start, start + np.cumsum(steps, axis=0)])


@FAST
@given(polylines(), st.booleans())
def test_fit_keeps_the_lane_ends_exactly(pts, refine):
    ctrl = fit_cubic_bezier(pts, refine=refine)
    assert ctrl.shape == (4, 2) and np.isfinite(ctrl).all()
    np.testing.assert_array_equal(ctrl[0], pts[0])
    np.testing.assert_array_equal(ctrl[-1], pts[-1])


@FAST
@given(polylines(), angles, st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)))
def test_fit_commutes_with_rotation_and_translation(pts, theta, shift):
    length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    moved = _rotate(pts, theta) + shift
    # the closed form (the default's decision to refine could flip on rounding at the threshold)
    expected = _rotate(fit_cubic_bezier(pts, refine=False), theta) + shift
    got = fit_cubic_bezier(moved, refine=False)
    assert np.abs(got - expected).max() <= 1e-6 * length


@SLOW
@given(polylines(max_points=12), angles, st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)))
def test_refined_fit_commutes_with_rotation_and_translation(pts, theta, shift):
    length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    moved = _rotate(pts, theta) + shift
    expected = _rotate(fit_cubic_bezier(pts, refine=True), theta) + shift
    got = fit_cubic_bezier(moved, refine=True)
    # the refinement stops at steps under 1e-10 of the lane length, but on a nearly straight polyline its optimum is
    # flat along a control point's leg: a 1 m shift moved one point 0.011 m of 72.6 m (1.5e-4) in a run of
    # 2026-12-24, so the invariance holds to 1e-3 of the length, far inside the prompts' 0.01 m rounding per 10 m
    assert np.abs(got - expected).max() <= 1e-3 * length


@st.composite
def bezier_controls(draw):
    """Control points of a lane-like cubic Bézier: 3 legs of 3..150 m within a factor 1.5 of each other, each turning
    by 0.15..0.9 rad from the one before (curved, no loop, no cusp)."""
    base = draw(st.floats(3.0, 100.0))
    legs = base * np.array(draw(st.lists(st.floats(1.0, 1.5), min_size=3, max_size=3)))
    turn = [0.0] + [draw(st.sampled_from([-1.0, 1.0])) * draw(st.floats(0.15, 0.9)) for _ in range(2)]
    heading = draw(angles) + np.cumsum(turn)
    start = np.array([draw(st.floats(-5e3, 5e3)), draw(st.floats(-5e3, 5e3))])
    steps = legs[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    return np.vstack([start, start + np.cumsum(steps, axis=0)])


@SLOW
@given(bezier_controls())
def test_refined_fit_recovers_a_sampled_bezier_closely(ctrl):
    pts = bezier_points(ctrl, 4001)
    fitted = fit_cubic_bezier(pts, refine=True)
    np.testing.assert_array_equal(fitted[[0, 3]], ctrl[[0, 3]])
    # the two curves are within a centimetre of each other, both ways, and far closer than the closed-form fit
    there, back = bezier_fit_error(pts, fitted)[0], bezier_fit_error(bezier_points(fitted, 4001), ctrl)[0]
    assert there < 0.01 and back < 0.01
    assert there < 0.1 * bezier_fit_error(pts, fit_cubic_bezier(pts, refine=False))[0]


# Béziers the refinement once missed (max distance of its fit, how far off its control points were): it needed
# more than 50 steps on the first, and the chord-length start lies in the basin of a wrong local minimum on the
# two with uneven control legs (speed falling 3.5x, growing 12x from end to end)
@pytest.mark.parametrize("ctrl", [
    [[0.0, 0.0], [-22.57, 144.09], [-7.93, 291.85], [90.05, 355.14]],  # 5.2 mm, control points 4.8 m off
    [[0.0, 0.0], [-66.16, 24.44], [-100.89, 22.07], [-118.77, 13.08]],  # 5.9 mm, 40 m off
    [[0.0, 0.0], [3.34, -5.5], [30.38, -75.52], [102.35, -109.64]],  # 9 cm, 55 m off
])
def test_refined_fit_recovers_these_beziers_exactly(ctrl):
    ctrl = np.array(ctrl)
    fitted = fit_cubic_bezier(bezier_points(ctrl, 20001), refine=True)
    assert np.abs(fitted - ctrl).max() < 1e-3


@FAST
@given(st.lists(st.tuples(coords, coords), min_size=4, max_size=4), st.integers(2, 500))
def test_bezier_points_start_and_end_at_the_end_control_points(ctrl, n):
    ctrl = np.array(ctrl)
    pts = bezier_points(ctrl, n)
    assert pts.shape == (n, 2)
    np.testing.assert_array_equal(pts[0], ctrl[0])
    np.testing.assert_array_equal(pts[-1], ctrl[3])
    # every point is a convex combination of the control points: inside their bounding box
    lo, hi = ctrl.min(axis=0), ctrl.max(axis=0)
    assert np.all(pts >= lo - _tol(ctrl)) and np.all(pts <= hi + _tol(ctrl))
