"""Names the nuScenes format fixes: its tables, map locations and prediction-challenge splits.

Both the reader (`scenarios.nuscenes`) and the writer of the embedded dataset (`scenarios.embedded.generate`)
import them from here.
"""
from __future__ import annotations

VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")  # the metadata folders nuScenes ships
SPLITS = ("train", "train_val", "val", "mini_train", "mini_val")  # the devkit's prediction-challenge splits
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
