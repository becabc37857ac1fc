"""The generated dataset as third-party readers see it: the records trajdata's nuScenes loader and the devkit's
tutorials read (six cameras + LIDAR_TOP per keyframe, scenes and map layers in all four locations, Singapore
driving on the left), read with the real nuscenes-devkit."""
from __future__ import annotations

import math

import numpy as np
import pytest

from scenarios.nuscenes_format import CAMERA_CHANNELS, EGO_CHANNEL, KEYFRAME_CHANNELS

VERSION = "v1.0-trainval"


@pytest.fixture(scope="module")
def nusc(small_dataroot):
    from nuscenes import NuScenes

    return NuScenes(VERSION, dataroot=str(small_dataroot), verbose=False)


def test_every_keyframe_has_six_cameras_and_the_lidar_with_linked_records(nusc, small_dataroot):
    """The devkit tutorial's `nusc.get('sample_data', sample['data']['CAM_FRONT'])` and trajdata's ego pose
    (CAM_FRONT's ego_pose) on every keyframe; each channel's keyframes chained by prev / next."""
    from pyquaternion import Quaternion

    assert len(CAMERA_CHANNELS) == 6
    assert {s["channel"]: s["modality"] for s in nusc.sensor} == {
        EGO_CHANNEL: "lidar", **{ch: "camera" for ch in CAMERA_CHANNELS}}
    for scene in nusc.scene:
        log = nusc.get("log", scene["log_token"])
        previous = {ch: "" for ch in KEYFRAME_CHANNELS}
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            assert set(sample["data"]) == set(KEYFRAME_CHANNELS)
            poses = set()
            for ch in KEYFRAME_CHANNELS:
                data = nusc.get("sample_data", sample["data"][ch])
                assert data["is_key_frame"] and data["channel"] == ch and data["sample_token"] == token
                assert data["prev"] == previous[ch]
                if previous[ch]:
                    assert nusc.get("sample_data", previous[ch])["next"] == data["token"]
                previous[ch] = data["token"]
                calibration = nusc.get("calibrated_sensor", data["calibrated_sensor_token"])
                assert nusc.get("sensor", calibration["sensor_token"])["channel"] == ch
                pose = nusc.get("ego_pose", data["ego_pose_token"])
                assert pose["timestamp"] == data["timestamp"] == sample["timestamp"]
                poses.add((*pose["translation"], *pose["rotation"]))
                path = nusc.get_sample_data_path(data["token"])
                assert path.startswith(str(small_dataroot)) and f"samples/{ch}/{log['logfile']}__{ch}__" in path
                if ch in CAMERA_CHANNELS:
                    assert path.endswith(".jpg") and (data["width"], data["height"]) == (1600, 900)
                    k = np.array(calibration["camera_intrinsic"])
                    assert k.shape == (3, 3) and k[0, 0] > 500 and k[2, 2] == 1.0
                    assert 0 < k[0, 2] < data["width"] and 0 < k[1, 2] < data["height"]
                    # the optical axis (camera z) lies level in the ego frame, in the channel's direction
                    axis = Quaternion(calibration["rotation"]).rotate([0.0, 0.0, 1.0])
                    assert abs(axis[2]) < 1e-6
                    assert (axis[0] > 0.5) == ch.startswith("CAM_FRONT") and (axis[0] < -0.3) == ch.startswith("CAM_BACK")
                    if ch.endswith("_LEFT") or ch.endswith("_RIGHT"):
                        assert (axis[1] > 0.5) == ch.endswith("_LEFT")
                else:
                    assert path.endswith(".pcd.bin") and calibration["camera_intrinsic"] == []
            assert len(poses) == 1  # one car, all sensors at the keyframe's time
            token = sample["next"]
        assert all(nusc.get("sample_data", t)["next"] == "" for t in previous.values())
    # the devkit's get_sample_data projects a camera's boxes with its intrinsics
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    _, boxes, intrinsic = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert intrinsic.shape == (3, 3) and math.isclose(intrinsic[2, 2], 1.0)
