"""Fuzzing the core's constructors and functions: valid output or a ValueError, never any other exception."""
from __future__ import annotations

import math
import os

import numpy as np
from hypothesis import HealthCheck, example, given, settings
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


def _number(x) -> bool:
    """A plain finite int or float: what every numeric field must accept (strings like "1" may go either way)."""
    return isinstance(x, (int, float)) and math.isfinite(x)


def _positive(x) -> bool:
    return _number(x) and x > 0


# a valid agent with at most one field swapped for a weird value (boundary values included): both directions of the
# check are exercised, an accepted value is a valid agent holding what was passed and a valid input is never refused
boundary = st.sampled_from([0, 0.0, -0.0, -1, 1e-300, float("nan"), float("inf"), "", "1", None])
AGENT_FIELDS = ("category", "speed", "accel", "length", "width", "past")


@FUZZ
@given(speed=coords, accel=coords, length=st.floats(min_value=0.1, max_value=30),
       width=st.floats(min_value=0.1, max_value=30), past=arrays(weird=False),
       swapped=st.sampled_from((None,) + AGENT_FIELDS), weird=st.one_of(boundary, numbers, arrays()))
@example(speed=0.0, accel=0.0, length=4.5, width=1.9, past=np.zeros((0, 2)), swapped="length", weird=0)  # the edges
@example(speed=0.0, accel=0.0, length=4.5, width=1.9, past=np.zeros((0, 2)), swapped="width", weird=-0.0)
@example(speed=0.0, accel=0.0, length=4.5, width=1.9, past=np.zeros((4, 2)), swapped=None, weird=None)
def test_target_agent(speed, accel, length, width, past, swapped, weird):
    fields = dict(category="vehicle.car", speed=speed, accel=accel, length=length, width=width, past=past)
    if swapped is not None:
        fields[swapped] = weird
    f = fields
    agent = _valid_or_value_error(lambda: TargetAgent(f["category"], f["speed"], f["accel"], 0.0, f["length"],
                                                      f["width"], past_xy=f["past"]))
    clean = (isinstance(f["category"], str) and f["category"] != "" and _number(f["speed"]) and _number(f["accel"])
             and _positive(f["length"]) and _positive(f["width"]) and isinstance(f["past"], np.ndarray)
             and f["past"].ndim == 2 and f["past"].shape[1] == 2 and np.isfinite(f["past"]).all())
    if clean:
        assert agent is not None, f"a valid agent was refused: {f}"
    if agent is None:
        return
    assert isinstance(agent.category, str) and agent.category == f["category"] != ""
    assert (agent.speed_mps, agent.accel_mps2) == (float(f["speed"]), float(f["accel"]))
    assert math.isfinite(agent.speed_mps) and math.isfinite(agent.accel_mps2)
    assert agent.length_m == float(f["length"]) > 0 and agent.width_m == float(f["width"]) > 0, f
    assert agent.past_xy.dtype == np.float64 and agent.past_xy.ndim == 2 and agent.past_xy.shape[1] == 2
    assert np.isfinite(agent.past_xy).all() and not agent.past_xy.flags.writeable
    np.testing.assert_array_equal(agent.past_xy, np.asarray(f["past"], dtype=np.float64).reshape(-1, 2))
    assert agent.past_yaw_rad.shape == (len(agent.past_xy),)


@FUZZ
@given(points=arrays(max_rows=8), step=numbers, refine=st.sampled_from([False, None, True]))
def test_fit_cubic_bezier(points, step, refine):
    ctrl = _valid_or_value_error(lambda: fit_cubic_bezier(points, step_m=step, refine=refine))
    if ctrl is not None:
        assert ctrl.shape == (4, 2) and np.all(np.isfinite(ctrl))


extents = st.floats(min_value=0.0, max_value=100.0)


@FUZZ
@given(ahead=st.one_of(extents, numbers), behind=st.one_of(extents, numbers), left=st.one_of(extents, numbers),
       res=st.one_of(st.floats(min_value=0.05, max_value=2.0), numbers))
def test_raster_config(ahead, behind, left, res):
    config = _valid_or_value_error(lambda: RasterConfig(meters_ahead=ahead, meters_behind=behind, meters_left=left,
                                                        resolution_m_per_px=res))
    # exactly the finite numbers that give a non-empty image (meters_right keeps its 25 m): no string or None gets in
    valid = (all(_number(v) for v in (ahead, behind, left, res)) and res > 0 and min(ahead, behind, left) >= 0
             and ahead + behind > 0)
    assert (config is not None) == valid, (ahead, behind, left, res)
    if config is not None:
        assert (config.meters_ahead, config.meters_behind, config.meters_left, config.resolution_m_per_px) == \
            (ahead, behind, left, res)


def _probabilities(k: int):
    """k non-negative weights normalised to sum to 1 (k = 0: none)."""
    return st.lists(st.floats(min_value=0.01, max_value=1.0), min_size=k, max_size=k).map(
        lambda w: [x / sum(w) for x in w])


@FUZZ
@given(traj=st.one_of(arrays(min_rows=12, max_rows=12, weird=False), arrays(max_rows=14)), k=st.integers(0, 3),
       prob=st.one_of(st.lists(numbers, max_size=3), numbers, st.none()), data=st.data())
def test_prediction(traj, k, prob, data):
    if prob is None:  # a third of the examples: k probabilities that sum to 1
        prob = data.draw(_probabilities(k))

    def build():
        t = np.asarray(traj, dtype=object)
        return Prediction(np.broadcast_to(t, (k,) + t.shape) if t.ndim == 2 else t, prob)

    prediction = _valid_or_value_error(build)
    clean = (isinstance(traj, np.ndarray) and traj.shape == (12, 2) and isinstance(prob, list) and len(prob) == k
             and all(_number(p) and p >= 0 for p in prob) and (k == 0 or abs(sum(prob) - 1) <= 1e-6))
    if clean:
        assert prediction is not None, "a valid prediction was refused"
    if prediction is None:
        return
    n = len(prediction.trajectories)
    assert prediction.trajectories.shape == (n, 12, 2) and prediction.probabilities.shape == (n,)
    assert np.isfinite(prediction.trajectories).all() and np.isfinite(prediction.probabilities).all()
    assert (prediction.probabilities >= 0).all() and (n == 0 or abs(prediction.probabilities.sum() - 1) <= 1e-4)
    if clean:
        np.testing.assert_array_equal(prediction.trajectories, np.broadcast_to(traj, (k, 12, 2)))
        np.testing.assert_array_equal(prediction.probabilities, prob)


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
