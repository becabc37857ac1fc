"""Physics baselines against nuscenes-devkit: the kinematic models on arrays, and the predictors on generated data."""
from __future__ import annotations

import numpy as np
import pytest
from nuscenes.prediction.models import physics as devkit

from simeval.predictor import make
from predictors.physics import kinematic_paths, physics_oracle
from simeval.errors import UserError
from simeval.geometry import world_to_agent
from simeval.scene import Pose, Scene, TargetAgent

DEVKIT_ORDER = [devkit._constant_acceleration_and_heading, devkit._constant_magnitude_accel_and_yaw_rate,
                devkit._constant_speed_and_yaw_rate, devkit._constant_velocity_heading_from_kinematics]


def _scene(v: float, a: float, w: float, future=None) -> Scene:
    return Scene(TargetAgent("vehicle.car", v, a, w, 4.5, 1.9), Pose(0.0, 0.0, np.pi / 2), future_xy=future)


@pytest.mark.parametrize("v,a,w", [(0.0, 0.0, 0.0), (12.3, -1.5, 0.21), (3.0, 2.0, -0.6), (25.0, 0.3, 0.02)])
def test_kinematic_models_equal_the_devkit_functions(v, a, w):
    # devkit kinematics in the agent frame: at the origin, heading +y
    yaw = np.pi / 2
    kin = (0.0, 0.0, v * np.cos(yaw), v * np.sin(yaw), a * np.cos(yaw), a * np.sin(yaw), v, w, a, yaw)
    ours = kinematic_paths(_scene(v, a, w))
    for i, fn in enumerate(DEVKIT_ORDER):
        np.testing.assert_allclose(ours[i], fn(kin, 6, 2), atol=1e-9)


def test_oracle_needs_the_future():
    with pytest.raises(UserError, match="ground-truth future"):
        physics_oracle(_scene(5.0, 0.0, 0.0))


def test_predictors_equal_devkit_on_generated_data(val_source):
    tokens = val_source.tokens[:60]
    scenes = [val_source.scene(t) for t in tokens]
    cv_dev = devkit.ConstantVelocityHeading(6, val_source.helper)
    oracle_dev = devkit.PhysicsOracle(6, val_source.helper)
    cv = make("cv").predict(scenes)
    oracle = make("oracle").predict(scenes)
    chosen = set()
    for tok, scene, p_cv, p_or in zip(tokens, scenes, cv, oracle):
        for ours, dev in ((p_cv, cv_dev(tok)), (p_or, oracle_dev(tok))):
            assert ours.trajectories.shape == (1, 12, 2) and ours.probabilities.tolist() == [1.0]
            dev_agent = world_to_agent(dev.prediction[0], scene.pose)  # the devkit predicts in the world frame
            np.testing.assert_allclose(ours.trajectories[0], dev_agent, atol=1e-6)
        paths = kinematic_paths(scene)
        chosen.add(int(np.argmin([np.abs(p - p_or.trajectories[0]).max() for p in paths])))
    assert len(chosen) >= 2, "the samples should exercise more than one of the oracle's models"
