"""Trajectory sets: the greedy cover, the cache, and the restricted unpickler for the official files."""
from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from predictors.trajectory_sets import (MODES_TO_EPSILON, TrajectorySet, build_cover_set, covers, greedy_cover,
                                        load_official, max_pointwise_distance, safe_unpickle, select_trajectory_set,
                                        trajectory_set_for)
from simeval.errors import UserError


def _futures(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(1, 13) / 2
    v, w = rng.uniform(0, 20, n), rng.normal(0, 0.2, n)
    heading = np.pi / 2 + w[:, None] * t
    return np.cumsum(np.stack([np.cos(heading), np.sin(heading)], -1) * (v[:, None, None] * 0.5), axis=1)


def _naive_greedy(futures: np.ndarray, eps: float) -> list[int]:
    cover = max_pointwise_distance(futures, futures) < eps
    uncovered = np.ones(len(futures), bool)
    chosen = []
    while uncovered.any():
        j = int(np.argmax((cover & uncovered[None]).sum(1)))
        chosen.append(j)
        uncovered &= ~cover[j]
    return chosen


@pytest.mark.parametrize("eps", [8.0, 4.0, 2.0])
def test_greedy_cover_covers_and_equals_the_textbook_greedy(eps):
    fut = _futures(400)
    idx = greedy_cover(fut, eps)
    assert idx.tolist() == _naive_greedy(fut.astype(np.float32), eps)
    assert greedy_cover(fut, eps, pruned=False).tolist() == idx.tolist()  # the benchmark's reference
    tset = TrajectorySet(fut[idx], eps)
    assert covers(tset, fut).all()
    assert len(set(idx.tolist())) == len(idx)


def test_smaller_epsilon_gives_more_modes():
    fut = _futures(600, seed=1)
    sizes = [len(build_cover_set(fut, e)) for e in (8.0, 4.0, 2.0)]
    assert sizes[0] < sizes[1] < sizes[2]


def test_set_hash_depends_on_content():
    fut = _futures(50).astype(np.float32)
    a, b = TrajectorySet(fut), TrajectorySet(fut.copy())
    assert a.sha == b.sha
    fut2 = fut.copy()
    fut2[0, 0, 0] += 0.01
    assert TrajectorySet(fut2).sha != a.sha


def test_set_from_generated_data_is_cached(train_source, tmp_path):
    src = train_source
    first = trajectory_set_for(src, modes=64, cache=tmp_path)
    files = list(tmp_path.glob("*.npy"))
    assert len(files) == 1
    again = trajectory_set_for(src, modes=64, cache=tmp_path)
    assert again.sha == first.sha and again.epsilon_m == MODES_TO_EPSILON[64]
    with pytest.raises(UserError, match="415"):
        trajectory_set_for(src, modes=100, cache=tmp_path)


def test_an_official_file_in_the_folder_is_the_set_of_its_modes(train_source, tmp_path):
    official = tmp_path / "epsilon_8.pkl"
    official.write_bytes(pickle.dumps(_futures(7).tolist()))
    by_modes = trajectory_set_for(train_source, modes=64, cache=tmp_path)
    default = trajectory_set_for(train_source, cache=tmp_path)  # the default is --modes 64
    assert by_modes.official and default.sha == by_modes.sha == load_official(official).sha and len(by_modes) == 7
    assert by_modes.label == "official epsilon_8.pkl"
    by_epsilon = trajectory_set_for(train_source, epsilon=8.0, cache=tmp_path)  # --epsilon: always the greedy cover
    other_modes = trajectory_set_for(train_source, modes=415, cache=tmp_path)  # no epsilon_4.pkl there
    assert not by_epsilon.official and by_epsilon.label == "greedy cover 8 m"
    assert not other_modes.official and other_modes.label == "greedy cover 4 m"


def test_select_trajectory_set_takes_a_file_or_the_modes_not_both(train_source, tmp_path):
    path = tmp_path / "mine.pkl"
    path.write_bytes(pickle.dumps(_futures(5).tolist()))
    tset = select_trajectory_set(None, path=path)  # a file needs no dataset
    assert len(tset) == 5 and tset.label == "mine.pkl" and tset.epsilon_m is None
    with pytest.raises(UserError, match="not both"):
        select_trajectory_set(train_source, modes=64, path=path)


# --- official files --------------------------------------------------------------------------------


def test_official_format_loads_as_lists_and_as_arrays(tmp_path):
    fut = _futures(64)
    as_lists = tmp_path / "epsilon_8.pkl"
    as_lists.write_bytes(pickle.dumps(fut.tolist()))  # the official files: a list of lists
    as_arrays = tmp_path / "arrays" / "epsilon_4.pkl"
    as_arrays.parent.mkdir()
    as_arrays.write_bytes(pickle.dumps([a for a in fut]))
    for path, eps in ((as_lists, 8.0), (as_arrays, 4.0)):
        tset = load_official(path)
        assert len(tset) == 64 and tset.epsilon_m == eps
        np.testing.assert_allclose(tset.trajectories, fut, atol=1e-5)


class _RunsCode:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _Evals:
    def __reduce__(self):
        return (eval, ("__import__('os').getcwd()",))


@pytest.mark.parametrize("payload", ["system", "eval", "object-array"])
def test_malicious_pickles_are_refused_without_running_anything(tmp_path, payload):
    marker = tmp_path / "pwned"
    obj = {"system": [_RunsCode(str(marker))], "eval": [_Evals()],
           "object-array": [np.array([_RunsCode(str(marker))], dtype=object)]}[payload]
    path = tmp_path / "epsilon_8.pkl"
    path.write_bytes(pickle.dumps(obj))
    with pytest.raises(UserError, match="refusing"):
        load_official(path)
    assert not marker.exists()
    with pytest.raises(pickle.UnpicklingError):
        safe_unpickle(path.read_bytes())


def test_wrong_shapes_and_missing_files_are_clear_errors(tmp_path):
    bad = tmp_path / "epsilon_2.pkl"
    bad.write_bytes(pickle.dumps([[1.0, 2.0], [3.0, 4.0]]))
    with pytest.raises(UserError, match=r"\(K, 12, 2\)"):
        load_official(bad)
    with pytest.raises(UserError, match="not found"):
        load_official(tmp_path / "nothing.pkl")
    truncated = tmp_path / "epsilon_4.pkl"
    truncated.write_bytes(pickle.dumps(_futures(4).tolist())[:50])
    with pytest.raises(UserError, match="not a readable"):
        load_official(truncated)


@pytest.mark.parametrize("name, label", [("epsilon_8.pkl", "official epsilon_8.pkl"), ("my_set.pkl", "my_set.pkl"),
                                         ("epsilon_8_mine.pkl", "epsilon_8_mine.pkl")])
def test_a_file_is_called_official_only_under_an_official_name(name, label, tmp_path):
    """A user's own --trajectory-set is named by its file in tables and metrics.json, not "official"."""
    path = tmp_path / name
    path.write_bytes(pickle.dumps(_futures(5).tolist()))
    assert load_official(path).label == label
