"""Lane baselines: lane-cv follows the centreline at the current speed, lane-idm stops behind a stopped car."""
from __future__ import annotations

import numpy as np
import pytest

from predictors.lane import LaneConstantVelocity, LaneIDM, idm_stations
from simeval.idm import IDM_MIN_GAP_M
from simeval.checks import check_predictor
from simeval.predictor import make
from simeval.scene import Lane, OtherAgent, Pose, Scene, TargetAgent

T12 = np.arange(1, 13) * 0.5


def _scene(offset_x=0.0, speed=10.0, agents=()):
    """A straight lane along +y through x = offset (the agent sits `-offset_x` right of... at x=0)."""
    lane = np.stack([np.full(201, offset_x), np.linspace(-20.0, 180.0, 201)], axis=1)
    return Scene(target=TargetAgent("vehicle.car", speed, 0.0, 0.0, 4.5, 1.9), pose=Pose(0.0, 0.0, 0.3),
                 current_lane=Lane("l", lane), agents=tuple(agents))


def test_lane_cv_drives_the_centreline_at_the_current_speed_and_settles_onto_it():
    traj = LaneConstantVelocity().predict([_scene(offset_x=1.0)])[0].trajectories[0]
    np.testing.assert_allclose(traj[:, 1], 10.0 * T12, atol=1e-6)  # along the lane at 10 m/s
    assert traj[0, 0] == pytest.approx(0.0, abs=0.3)  # starts near the agent (1 m right of the centreline)
    np.testing.assert_allclose(traj[4:, 0], 1.0, atol=1e-6)  # on the centreline after SETTLE_S = 2 s


def test_lane_idm_keeps_speed_on_a_free_road_and_stops_behind_a_stopped_car():
    free = LaneIDM().predict([_scene()])[0].trajectories[0]
    np.testing.assert_allclose(free[:, 1], 10.0 * T12, rtol=1e-3)  # desired speed = current speed: unchanged
    # 35.5 m bumper to bumper at 10 m/s: IDM (decel clipped at 2 m/s^2 as nuPlan's) stops before the car
    stopped = OtherAgent("vehicle.car", (0.0, 40.0), np.pi / 2, 4.5, 1.9, speed_mps=0.0, token="s")
    traj = LaneIDM().predict([_scene(agents=[stopped])])[0].trajectories[0]
    gap_at_end = 40.0 - traj[-1, 1] - 4.5
    assert IDM_MIN_GAP_M - 1e-6 <= gap_at_end < 10.0
    assert (traj[-1, 1] - traj[-2, 1]) / 0.5 < 3.0  # down from 10 m/s, closing in slowly at 6 s
    assert np.all(np.diff(traj[:, 1]) >= -1e-9)  # never backwards


def test_idm_stations_follow_a_leader_at_its_speed():
    s = idm_stations(10.0, 10.0, (20.0, 10.0))  # a leader 20 m ahead at the same speed: a steady follow
    assert s[-1] == pytest.approx(60.0, rel=0.1)


@pytest.mark.parametrize("name", ["lane-cv", "lane-idm"])
def test_lane_baselines_are_registered_and_conform(name, val_source):
    predictor = make(name)
    assert predictor.name == name and not predictor.uses_image and not predictor.uses_text
    check_predictor(predictor, [val_source.scene(t) for t in val_source.tokens[:6]])
