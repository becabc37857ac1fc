"""Parity of simeval.metric.open_loop with the nuscenes-devkit's prediction metrics on arrays (no dataset needed)."""
from __future__ import annotations

import json
from pathlib import Path

import nuscenes.eval.prediction as devkit_prediction
import numpy as np
import pytest
from nuscenes.eval.prediction.data_classes import Prediction as DevkitPrediction
from nuscenes.eval.prediction.metrics import deserialize_metric

from simeval.metric.open_loop import (
    K_TO_REPORT,
    StackedPredictions,
    compute_open_loop,
    rank_modes,
    stack_predictions,
    stack_top_modes,
    top_modes,
)


def official_metrics():
    """MinFDEK, MinADEK, MissRateTopK exactly as configured in the devkit's predict_2020_icra.json."""
    cfg = json.loads((Path(devkit_prediction.__file__).parent / "configs" / "predict_2020_icra.json").read_text())
    return [deserialize_metric(m, None) for m in cfg["metrics"] if m["name"] != "OffRoadRate"]


def devkit_values(trajs, probs, gts):
    """Per-sample devkit metric rows {name: (N, 3)} by the devkit's own per-sample loop."""
    metrics = official_metrics()
    out = {m.name: np.zeros((len(trajs), m.shape)) for m in metrics}
    for i, (t, p, g) in enumerate(zip(trajs, probs, gts)):
        pred = DevkitPrediction("inst", "samp", np.asarray(t), np.asarray(p))
        for m in metrics:
            out[m.name][i] = m(np.asarray(g), pred)
    return out


def assert_parity(trajs, probs, gts):
    ours = compute_open_loop(stack_predictions(trajs, probs, gts))
    theirs = devkit_values(trajs, probs, gts)
    np.testing.assert_allclose(ours.min_ade, theirs["MinADEK"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(ours.min_fde, theirs["MinFDEK"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(ours.miss, theirs["MissRateTopK_2"], atol=1e-6, rtol=0)
    # the split means, keyed like the devkit's compute_metrics output
    res = ours.devkit_results()
    for name, rows in theirs.items():
        np.testing.assert_allclose(res[name]["RowMean"], rows.mean(axis=0), atol=1e-6, rtol=0)
    return ours


def random_split(rng, n, mode_counts, spread=3.0):
    gts = np.cumsum(rng.normal(0, 1.5, size=(n, 12, 2)), axis=1)
    trajs, probs = [], []
    for i in range(n):
        k = int(mode_counts[i])
        trajs.append(gts[i][None] + rng.normal(0, spread, size=(k, 12, 2)).cumsum(axis=1) / 3)
        p = rng.random(k)
        probs.append(p / p.sum())
    return trajs, probs, gts


def test_official_config_is_what_we_report():
    names = {m.name: m for m in official_metrics()}
    assert set(names) == {"MinADEK", "MinFDEK", "MissRateTopK_2"}
    for m in names.values():
        assert tuple(m.k_to_report) == K_TO_REPORT
    assert names["MissRateTopK_2"].tolerance == 2


@pytest.mark.parametrize("seed", [0, 1])
def test_parity_mixed_mode_counts(seed):
    # 1 mode (physics baselines), fewer than 5 and 10, exactly 10, more, and the 25-mode cap
    rng = np.random.default_rng(seed)
    counts = rng.choice([1, 2, 4, 5, 7, 10, 13, 25], size=300)
    ours = assert_parity(*random_split(rng, 300, counts))
    assert ours.min_ade.shape == (300, 3)
    # a running minimum never increases with k
    assert np.all(np.diff(ours.min_ade, axis=1) <= 1e-12)


def test_single_mode_reports_the_same_value_for_every_k():
    rng = np.random.default_rng(3)
    ours = assert_parity(*random_split(rng, 40, np.ones(40, dtype=int)))
    np.testing.assert_array_equal(ours.min_ade[:, 0], ours.min_ade[:, 2])
    np.testing.assert_array_equal(ours.miss[:, 0], ours.miss[:, 1])


@pytest.mark.parametrize("k", [3, 16, 17, 25])
def test_parity_with_tied_probabilities(k):
    # ties: the devkit's argsort order decides which tied mode counts as "top 1"; we must agree
    rng = np.random.default_rng(k)
    trajs, _, gts = random_split(rng, 60, np.full(60, k), spread=6.0)
    probs = [np.round(rng.integers(1, 4, size=k) / 10, 1) for _ in range(60)]  # many exact ties
    probs[0] = np.full(k, 1.0 / k)  # all tied
    assert_parity(trajs, probs, gts)


def test_miss_rule_is_greater_or_equal_two_metres():
    gt = np.zeros((12, 2))
    gt[:, 1] = np.arange(1, 13)
    exactly = gt.copy()
    exactly[5, 0] = 2.0  # largest pointwise error exactly 2 m -> a miss
    below = gt.copy()
    below[5, 0] = np.nextafter(2.0, 0.0)  # just under 2 m -> a hit
    trajs = [exactly[None], below[None], np.stack([exactly, below])]
    probs = [np.ones(1), np.ones(1), np.array([0.6, 0.4])]
    ours = assert_parity(trajs, probs, [gt, gt, gt])
    np.testing.assert_array_equal(ours.miss, [[1, 1, 1], [0, 0, 0], [1, 0, 0]])


def test_perfect_prediction_scores_zero():
    rng = np.random.default_rng(5)
    _, _, gts = random_split(rng, 10, np.ones(10, dtype=int))
    ours = compute_open_loop(stack_predictions([g[None] for g in gts], [np.ones(1)] * 10, gts))
    assert all(v == 0 for v in ours.summary().values())


def test_top_modes_matches_devkit_order_and_caps_at_25():
    rng = np.random.default_rng(6)
    trajs = rng.normal(size=(64, 12, 2))
    probs = rng.random(64)
    probs /= probs.sum()
    t, p = top_modes(trajs, probs)
    assert t.shape == (25, 12, 2) and p.shape == (25,)
    assert np.all(np.diff(p) <= 0)
    np.testing.assert_array_equal(p, np.sort(probs)[::-1][:25])
    DevkitPrediction("i", "s", t, p)  # passes the devkit's is_valid
    # keeping the 25 most probable of 64 changes nothing for k <= 10
    gt = rng.normal(size=(12, 2))
    full = compute_open_loop(stack_predictions([trajs], [probs], [gt]))
    cut = compute_open_loop(stack_predictions([t], [p], [gt]))
    np.testing.assert_array_equal(full.min_ade, cut.min_ade)


def test_rank_modes_puts_padding_after_real_modes():
    probs = np.array([[0.2, 0.8, 0.0], [0.1, 0.3, 0.6]])
    order = rank_modes(probs, np.array([2, 3]))
    np.testing.assert_array_equal(order, [[1, 0, 0], [2, 1, 0]])


def test_vectorized_over_padding_equals_one_row_at_a_time():
    rng = np.random.default_rng(7)
    trajs, probs, gts = random_split(rng, 50, rng.integers(1, 26, size=50))
    whole = compute_open_loop(stack_predictions(trajs, probs, gts))
    for i in range(0, 50, 7):
        one = compute_open_loop(stack_predictions(trajs[i:i + 1], probs[i:i + 1], gts[i:i + 1]))
        np.testing.assert_array_equal(whole.min_fde[i], one.min_fde[0])


@pytest.mark.parametrize("bad", ["empty-sample", "wrong-shape", "length-mismatch"])
def test_bad_stacks_raise_clear_errors(bad):
    gt = np.zeros((12, 2))
    with pytest.raises(ValueError, match="stack_predictions"):
        if bad == "empty-sample":
            stack_predictions([np.zeros((0, 12, 2))], [np.zeros(0)], [gt])
        elif bad == "wrong-shape":
            stack_predictions([np.zeros((2, 6, 2))], [np.ones(2) / 2], [gt])
        else:
            stack_predictions([np.zeros((1, 12, 2))], [np.ones(1), np.ones(1)], [gt])
    with pytest.raises(ValueError, match="no predictions"):
        compute_open_loop(StackedPredictions(np.zeros((0, 1, 12, 2)), np.zeros((0, 1)), np.zeros((0, 1), bool), np.zeros((0, 12, 2))))


@pytest.mark.parametrize("max_modes", [25, 3])
def test_stack_top_modes_equals_top_modes_per_sample(max_modes):
    rng = np.random.default_rng(8)
    trajs, probs, gts = random_split(rng, 60, rng.choice([1, 4, 30, 64], size=60))
    probs[1] = np.full(len(probs[1]), 1.0 / len(probs[1]))  # ties
    stacked = stack_top_modes(trajs, probs, gts, max_modes)
    for i in range(60):
        t, p = top_modes(trajs[i], probs[i], max_modes)
        n = len(p)
        assert stacked.num_modes[i] == n
        np.testing.assert_array_equal(stacked.trajectories[i, :n], t)
        np.testing.assert_array_equal(stacked.probabilities[i, :n], p)
