"""`simeval nuscenes`: submission records, the Table I report, and the command end to end on generated data."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from nuscenes.eval.prediction.data_classes import Prediction as DevkitPrediction

from predictors.base import Prediction
from simeval.geometry import agent_to_world
from simeval.report import TABLE_I_COLUMNS, ModelResult, format_table, read_metrics_json, table_i, write_metrics_csv, write_metrics_json
from simeval.scene import Pose, Scene, TargetAgent
from simeval.submission import SubmissionWriter, load_submission, submission_record, validate_records


def toy_scene(yaw=0.6):
    future = np.stack([np.linspace(0.2, 1.0, 12), np.arange(1, 13) * 1.5], axis=1)
    return Scene(target=TargetAgent("vehicle.car", 3.0, 0.0, 0.0, 4.5, 1.9), pose=Pose(400.0, 900.0, yaw),
                 future_xy=future, instance_token="a" * 32, sample_token="b" * 32)


def test_submission_record_is_global_frame_top25_and_devkit_valid():
    scene = toy_scene()
    rng = np.random.default_rng(0)
    traj = rng.normal(size=(40, 12, 2)) * 3
    prob = rng.random(40)
    prob /= prob.sum()
    rec = submission_record(scene, Prediction(traj, prob))
    assert set(rec) == {"instance", "sample", "prediction", "probabilities"}
    pred = DevkitPrediction.deserialize(rec)  # runs the devkit's is_valid
    assert pred.prediction.shape == (25, 12, 2)
    best = int(np.argmax(prob))
    np.testing.assert_allclose(pred.prediction[0], agent_to_world(traj[best], scene.pose))
    assert pred.probabilities[0] == prob.max()


def test_submission_writer_is_valid_json_even_when_interrupted(tmp_path):
    scene = toy_scene()
    path = tmp_path / "sub.json"
    with pytest.raises(KeyboardInterrupt):
        with SubmissionWriter(path) as w:
            w.write(submission_record(scene, Prediction(scene.future_xy[None], np.ones(1))))
            raise KeyboardInterrupt
    records = load_submission(path)
    assert len(records) == 1 and records[0]["instance"] == "a" * 32


def test_validate_records_names_the_bad_record():
    good = submission_record(toy_scene(), Prediction(np.zeros((1, 12, 2)), np.ones(1)))
    bad = dict(good, probabilities=[0.5, 0.5])
    with pytest.raises(ValueError, match="record 1"):
        validate_records([good, bad])


def test_table_i_layout_and_files(tmp_path):
    metrics = {"MinADEK_1": 4.61, "MinADEK_5": 4.61, "MinADEK_10": 4.61, "MissRateTopK_2_1": 0.91,
               "MissRateTopK_2_5": 0.91, "MissRateTopK_2_10": 0.91, "MinFDEK_1": 11.21, "MinFDEK_5": 11.21, "MinFDEK_10": 11.21}
    results = [ModelResult("cv", False, False, 1, 0, metrics, 10),
               ModelResult("joint", True, True, 64, 159_000_000, dict(metrics, MinADEK_1=3.93), 10)]
    text = table_i(results)
    header = text.splitlines()[0].split()
    assert header == TABLE_I_COLUMNS
    assert "159M" in text and "3.93" in text and "11.21" in text
    meta, back = read_metrics_json(write_metrics_json(tmp_path / "m.json", results, {"split": "val"}))
    assert back == results and meta == {"split": "val"}
    with open(write_metrics_csv(tmp_path / "m.csv", results)) as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == ["cv", "joint"] and float(rows[1]["minADE_1"]) == 3.93


def test_format_table_aligns_columns():
    text = format_table(["Name", "Value"], [["a", 1.0], ["longer", 12.345]])
    lines = text.splitlines()
    assert len({len(line) for line in lines[1:]}) == 1
    assert lines[3].endswith("12.35")
