"""Fuzzing the core's constructors and functions: valid output or a ValueError, never any other exception."""
from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from simeval.geometry import fit_cubic_bezier
from simeval.predictor import Prediction
from simeval.representations import RasterConfig, bezier_prompt, discretized_prompt, rasterize
from simeval.scene import Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent

# derandomized: the same examples every run, so CI never fails by chance (explore with HYPOTHESIS_FUZZ_EXAMPLES)
FUZZ = settings(max_examples=int(os.environ.get("HYPOTHESIS_FUZZ_EXAMPLES", 60)), deadline=None, derandomize="HYPOTHESIS_FUZZ_EXAMPLES" not in os.environ,
                suppress_health_check=[HealthCheck.too_slow])
numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                    st.floats(min_value=-200, max_value=200), st.integers(-5, 5), st.none(), st.text(max_size=3))
coords = st.floats(min_value=-150, max_value=150, allow_nan=False)


def arrays(min_rows=0, max_rows=6, cols=2, weird=True):
    good = st.lists(st.lists(coords, min_size=cols, max_size=cols), min_size=min_rows, max_size=max_rows)
    if not weird:
        return good.map(lambda rows: np.array(rows, dtype=np.float64).reshape(-1, cols))
    bad = st.one_of(st.lists(numbers, max_size=4), st.lists(st.lists(numbers, max_size=3), max_size=4), numbers)
    return st.one_of(good.map(lambda rows: np.array(rows, dtype=np.float64).reshape(-1, cols)), bad)


def _valid_or_value_error(build):
    try:
        return build()
    except ValueError:
        return None


@FUZZ
@given(speed=numbers, accel=numbers, length=numbers, width=numbers, past=arrays(), category=st.one_of(st.text(max_size=8), numbers))
def test_target_agent(speed, accel, length, width, past, category):
    _valid_or_value_error(lambda: TargetAgent(category, speed, accel, 0.0, length, width, past_xy=past))


@FUZZ
@given(points=arrays(max_rows=8), step=numbers, refine=st.sampled_from([False, None, True]))
def test_fit_cubic_bezier(points, step, refine):
    ctrl = _valid_or_value_error(lambda: fit_cubic_bezier(points, step_m=step, refine=refine))
    if ctrl is not None:
        assert ctrl.shape == (4, 2) and np.all(np.isfinite(ctrl))


@FUZZ
@given(ahead=numbers, behind=numbers, left=numbers, res=numbers)
def test_raster_config(ahead, behind, left, res):
    _valid_or_value_error(lambda: RasterConfig(meters_ahead=ahead, meters_behind=behind, meters_left=left,
                                               resolution_m_per_px=res))


@FUZZ
@given(traj=arrays(max_rows=14), prob=st.one_of(st.lists(numbers, max_size=3), numbers), k=st.integers(0, 3))
def test_prediction(traj, prob, k):
    def build():
        t = np.asarray(traj, dtype=object)
        return Prediction(np.broadcast_to(t, (k,) + t.shape) if t.ndim == 2 else t, prob)

    _valid_or_value_error(build)


lanes = st.lists(arrays(min_rows=2, max_rows=8, weird=False), max_size=3)


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(current=st.one_of(st.none(), arrays(min_rows=2, max_rows=10, weird=False)), outgoing=lanes, nearby=lanes,
       agents=st.lists(st.tuples(coords, coords, st.floats(-7, 7), st.floats(0.3, 20), st.floats(0.3, 4)), max_size=4),
       drivable=st.lists(arrays(min_rows=3, max_rows=6, weird=False), max_size=2), yaw=st.floats(-7, 7))
def test_prompts_and_raster_of_any_valid_scene(current, outgoing, nearby, agents, drivable, yaw):
    def build():
        return Scene(target=TargetAgent("vehicle.car", 5.0, 0.2, 0.01, 4.5, 1.9), pose=Pose(100.0, -40.0, yaw),
                     current_lane=None if current is None else Lane("c", current),
                     outgoing_lanes=tuple(Lane(f"o{i}", p) for i, p in enumerate(outgoing)),
                     nearby_lanes=tuple(Lane(f"n{i}", p) for i, p in enumerate(nearby)),
                     agents=tuple(OtherAgent("vehicle.car", (x, y), w, le, wi) for x, y, w, le, wi in agents),
                     map=MapLayers(drivable_area=tuple(drivable)))

    scene = _valid_or_value_error(build)
    if scene is None:
        return
    for prompt in (bezier_prompt(scene), discretized_prompt(scene)):
        assert isinstance(prompt, str) and "Prediction Vehicle" in prompt
    raster = rasterize(scene)
    assert raster.dtype == np.uint8 and raster.shape == RasterConfig().shape


def test_a_tiny_step_is_a_value_error_not_a_memory_error():
    import pytest

    with pytest.raises(ValueError, match="larger step_m"):
        fit_cubic_bezier(np.array([[0.0, 0.0], [100.0, 0.0], [150.0, 3.0]]), step_m=1e-6)
