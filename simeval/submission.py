"""nuScenes prediction-challenge submissions: devkit `Prediction` records in the global frame, written as they come.

A submission is a JSON list of records `{"instance", "sample", "prediction", "probabilities"}` with
`prediction` (K <= 25, 12, 2) [m] in the world (global) frame and the K most probable modes, most
probable first -- exactly what `nuscenes.eval.prediction.compute_metrics` reads. Records are built
through the devkit's own `Prediction` class, so each one passes `Prediction.is_valid`.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

from nuscenes.eval.prediction.data_classes import Prediction as DevkitPrediction

from simeval.geometry import agent_to_world
from simeval.metric.open_loop import MAX_MODES, top_modes


def submission_record(scene, prediction, max_modes: int = MAX_MODES) -> dict[str, Any]:
    """One devkit record for `prediction` (simeval.predictor.Prediction, agent frame) of `scene`.

    The modes are cut to the `max_modes` most probable and moved to the global frame with `scene.pose`.
    """
    if not scene.instance_token or not scene.sample_token:
        raise ValueError("submission_record: the scene has no nuScenes instance / sample token; "
                         "only scenes from a nuScenes source can go into a submission")
    traj, prob = top_modes(prediction.trajectories, prediction.probabilities, max_modes)  # (K, 12, 2), (K,)
    world = agent_to_world(traj, scene.pose)  # (K, 12, 2) global frame
    return DevkitPrediction(scene.instance_token, scene.sample_token, world, prob).serialize()


def validate_records(records: Sequence[dict[str, Any]]) -> None:
    """Raise ValueError naming the first record that the devkit's `Prediction.is_valid` refuses."""
    for i, rec in enumerate(records):
        try:
            DevkitPrediction.deserialize(rec)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"submission record {i} ({rec.get('instance', '?')}_{rec.get('sample', '?')}): {exc}") from exc


class SubmissionWriter:
    """Writes a submission JSON list record by record, so an interrupted run keeps what it predicted.

    Use as a context manager; the file is a valid JSON list after `close()` (also on an exception).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w")
        self._file.write("[")
        self.count = 0

    def write(self, record: dict[str, Any]) -> None:
        self._file.write(("\n" if self.count == 0 else ",\n") + json.dumps(record, allow_nan=False))  # valid JSON
        self.count += 1

    def close(self) -> None:
        if not self._file.closed:
            self._file.write("\n]\n")
            self._file.close()

    def __enter__(self) -> "SubmissionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def load_submission(path: str | Path) -> list[dict[str, Any]]:
    """Read a submission file and check every record with the devkit."""
    path = Path(path)
    try:
        records = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable submission JSON list ({exc})") from exc
    if not isinstance(records, list):
        raise ValueError(f"{path}: a submission is a JSON list of records, got {type(records).__name__}")
    validate_records(records)
    return records

