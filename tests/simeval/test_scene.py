from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from simeval.scene import Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent


def _target(**kw):
    args = dict(category="vehicle.car", speed_mps=5.0, accel_mps2=0.1, yaw_rate_radps=0.0, length_m=4.5, width_m=1.9,
                past_xy=[[0, -7.5], [0, -5], [0, -2.5]])
    args.update(kw)
    return TargetAgent(**args)


def test_valid_scene_is_frozen_and_read_only():
    scene = Scene(target=_target(), pose=Pose(1, 2, 0.3), current_lane=Lane("a", [[0, -10], [0, 10]]),
                  future_xy=np.zeros((12, 2)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        scene.target = _target()  # type: ignore[misc]
    with pytest.raises(ValueError):
        scene.future_xy[0, 0] = 1.0
    assert scene.target.past_yaw_rad.shape == (3,)
    assert scene.target.state_vector.dtype == np.float32


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: _target(speed_mps=float("nan")), "speed_mps"),
        (lambda: _target(past_xy=[[0, 1, 2]]), "past_xy"),
        (lambda: _target(past_xy=[[0, np.inf]]), "past_xy"),
        (lambda: _target(width_m=0), "width_m"),
        (lambda: Lane("lane-7", [[0, 0]]), "lane-7"),
        (lambda: OtherAgent("vehicle.car", [1, 2, 3], 0.0, 4, 2), "xy"),
        (lambda: MapLayers(drivable_area=[[[0, 0], [1, 1]]]), "drivable_area"),
        (lambda: Scene(target=_target(), pose=Pose(0, 0, 0), future_xy=np.zeros((6, 2))), "future_xy"),
        (lambda: Pose(0, float("inf"), 0), "y_m"),
    ],
)
def test_validation_names_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()
