"""Speed of simeval.metric.open_loop (vectorized over the split) against the devkit's per-sample metric loop.

Run: /work/venv/bin/python benchmarks/metrics.py [N]   (N samples, default 9041 = the real nuScenes val split)
Prints both times and the largest difference between the two results.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import nuscenes.eval.prediction as devkit_prediction
from nuscenes.eval.prediction.data_classes import Prediction as DevkitPrediction
from nuscenes.eval.prediction.metrics import deserialize_metric

from simeval.metric.open_loop import compute_open_loop, stack_predictions, stack_top_modes


def main(n: int = 9041, modes: int = 25) -> None:
    rng = np.random.default_rng(0)
    gts = np.cumsum(rng.normal(0, 1.5, size=(n, 12, 2)), axis=1)
    trajs = [g[None] + rng.normal(0, 2, size=(modes, 12, 2)).cumsum(axis=1) for g in gts]
    probs = [p / p.sum() for p in rng.random((n, modes))]

    compute_open_loop(stack_predictions(trajs[:10], probs[:10], gts[:10]))  # warm-up
    t0 = time.perf_counter()
    ours = compute_open_loop(stack_predictions(trajs, probs, gts))
    t_ours = time.perf_counter() - t0

    cfg = json.loads((Path(devkit_prediction.__file__).parent / "configs" / "predict_2020_icra.json").read_text())
    metrics = [deserialize_metric(m, None) for m in cfg["metrics"] if m["name"] != "OffRoadRate"]
    t0 = time.perf_counter()
    rows = {m.name: np.zeros((n, 3)) for m in metrics}
    for i in range(n):
        pred = DevkitPrediction("i", "s", trajs[i], probs[i])
        for m in metrics:
            rows[m.name][i] = m(gts[i], pred)
    t_devkit = time.perf_counter() - t0

    diff = max(np.abs(ours.min_ade - rows["MinADEK"]).max(), np.abs(ours.min_fde - rows["MinFDEK"]).max(),
               np.abs(ours.miss - rows["MissRateTopK_2"]).max())
    print(f"{n} samples x {modes} modes: simeval {t_ours * 1e3:.0f} ms, devkit loop {t_devkit * 1e3:.0f} ms "
          f"({t_devkit / t_ours:.0f}x), max |difference| {diff:.2e}")

    # a CoverNet-shaped split: one shared 64-trajectory set, softmax probabilities, cut to the top 25
    tset = rng.normal(0, 5, size=(64, 12, 2)).cumsum(axis=1)
    p64 = rng.random((n, 64))
    p64 /= p64.sum(axis=1, keepdims=True)
    t0 = time.perf_counter()
    compute_open_loop(stack_top_modes([tset] * n, list(p64), gts))
    print(f"{n} samples x 64 modes (top 25 kept): simeval {(time.perf_counter() - t0) * 1e3:.0f} ms")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 9041)
