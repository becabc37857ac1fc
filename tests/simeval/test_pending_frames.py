"""MetricsAccumulator with PendingFrames: built when first read, one call per run, counted as frames given at once."""
from __future__ import annotations

import numpy as np
import pytest

from simeval.closed_loop import MetricsAccumulator
from simeval.metric import PendingFrame, TraceFrame, TrackBoxes, build_frames


def _frame(x: float, speed: float = 10.0, off_m: float = 0.0) -> TraceFrame:
    return TraceFrame(ego_length_m=4.0, ego_width_m=2.0, ego_xy_m=np.array([x, 0.5 * x]), ego_yaw_rad=0.3,
                      ego_speed_mps=speed, ego_accel_mps2=0.0, ego_yaw_rate_radps=0.0, tracks=TrackBoxes(),
                      ego_corner_drivable_distance_m=np.full(4, off_m), ego_within_one_lane=True,
                      ego_lane_token=None, ego_lane_xy_m=None, current_lane_heading_rad=0.1 * x)


class _Builder:
    """A simulator's batch builder: states (x, speed, off) -> TraceFrames, counting its calls."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def __call__(self, states):
        self.calls.append(len(states))
        return [_frame(*s) for s in states]


def test_pending_frames_are_built_in_one_call_when_first_read_and_count_as_frames_given_at_once():
    states = [(0.0, 9.0, 0.0), (1.0, 10.0, 0.0), (2.5, 11.0, 0.5), (4.0, 12.0, 0.0), (5.0, 13.0, 0.0)]
    given, deferred, builder = MetricsAccumulator(dt_s=0.1), MetricsAccumulator(dt_s=0.1), _Builder()
    given.start(_frame(*states[0]))
    deferred.start(PendingFrame(states[0], builder))
    for s in states[1:3]:
        given.update(_frame(*s), collided=False)
        deferred.update(PendingFrame(s, builder), collided=False)
    assert builder.calls == [] and deferred.steps == 2  # nothing built before a read
    assert deferred.progress_m == given.progress_m and builder.calls == [3]  # the first read builds them all
    deferred.update(_frame(*states[3]), collided=False)  # a TraceFrame after pending ones: counted in order
    given.update(_frame(*states[3]), collided=False)
    deferred.update(PendingFrame(states[4], builder), collided=True)
    given.update(_frame(*states[4]), collided=True)
    a, b = deferred.result(), given.result()
    assert builder.calls == [3, 1]
    assert a == b and a.progress_m > 0 and not a.drivable_area_compliance  # the 0.5 m corner is off the road
    assert deferred.speeds == given.speeds == [10.0, 11.0, 12.0, 13.0]
    assert [f.ego_xy_m.tolist() for f in deferred.frames] == [f.ego_xy_m.tolist() for f in given.frames]


def test_build_frames_builds_each_run_of_one_builder_by_one_call_and_checks_the_count():
    one, other = _Builder(), _Builder()
    frames = build_frames([PendingFrame((0.0, 1.0, 0.0), one), PendingFrame((1.0, 1.0, 0.0), one), _frame(2.0),
                           PendingFrame((3.0, 1.0, 0.0), other), PendingFrame((4.0, 1.0, 0.0), one)])
    assert [f.ego_xy_m[0] for f in frames] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert one.calls == [2, 1] and other.calls == [1]
    def short(states):  # one frame, whatever it is given
        return [_frame(0.0)]

    with pytest.raises(ValueError, match="expected 2 frames, got 1"):
        build_frames([PendingFrame(1, short), PendingFrame(2, short)])


def test_many_frames_checked_at_once_raise_the_constructor_s_error():
    kw = dict(ego_length_m=[4.0, 4.0], ego_width_m=[2.0, 2.0], ego_xy_m=np.zeros((2, 2)), ego_yaw_rad=[0.0, 0.0],
              ego_speed_mps=[1.0, 1.0], ego_accel_mps2=[0.0, 0.0], ego_yaw_rate_radps=[0.0, 0.0],
              tracks=[TrackBoxes(), TrackBoxes()], ego_corner_drivable_distance_m=np.zeros((2, 4)),
              ego_within_one_lane=[True, False], ego_lane_token=["a", None],
              ego_lane_xy_m=[np.array([[0.0, 0.0], [1.0, 0.0]]), None], current_lane_heading_rad=[0.0, None])
    frames = TraceFrame.many(**kw)
    single = [TraceFrame(**{k: v[i] for k, v in kw.items()}) for i in range(2)]
    assert len(frames) == 2
    for f, g in zip(frames, single):
        assert f.ego_lane_token == g.ego_lane_token and f.ego_within_one_lane == g.ego_within_one_lane
        assert not f.ego_xy_m.flags.writeable and np.array_equal(f.ego_corner_drivable_distance_m,
                                                                 g.ego_corner_drivable_distance_m)
    bad = dict(kw, ego_speed_mps=[1.0, np.nan])
    with pytest.raises(ValueError, match="TraceFrame.ego_speed_mps: expected a finite number, got nan"):
        TraceFrame.many(**bad)
    with pytest.raises(ValueError, match="a lane token needs a centreline"):
        TraceFrame.many(**dict(kw, ego_lane_token=["a", "b"]))
