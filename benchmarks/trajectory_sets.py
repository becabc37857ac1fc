"""The greedy cover of `predictors.trajectory_sets` against the textbook one (every pair's distance at every step),
on the training futures of the embedded dataset, the two in one process.

    SIMEVAL_HOME=... python benchmarks/trajectory_sets.py [--epsilon 8 4 2] [--futures N]

For each epsilon: the seconds of `greedy_cover` (the last step's distance first, every step only for the pairs it
leaves within epsilon) and of the same greedy loop over the full `max_pointwise_distance` blocks, their ratio, and
whether the two chose the same trajectories in the same order.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import sparse

from predictors.trajectory_sets import greedy_cover, max_pointwise_distance


def textbook_cover(futures: np.ndarray, epsilon_m: float) -> np.ndarray:
    """The greedy cover from every pair's full distance (what greedy_cover computed before its pruning)."""
    n = len(futures)
    chunk = max(8, 1_000_000 // n)
    rows, cols = [], []
    for start in range(0, n, chunk):
        r, c = np.nonzero(max_pointwise_distance(futures[start:start + chunk], futures) < epsilon_m)
        rows.append(r + start)
        cols.append(c)
    r, c = np.concatenate(rows), np.concatenate(cols)
    cover = sparse.csr_matrix((np.ones(len(r), dtype=np.int32), (r, c)), shape=(n, n))
    counts = np.asarray(cover.sum(axis=1)).ravel().astype(np.int64)
    uncovered, chosen = np.ones(n, dtype=bool), []
    while uncovered.any():
        j = int(np.argmax(counts))
        chosen.append(j)
        newly = cover.indices[cover.indptr[j]:cover.indptr[j + 1]]
        newly = newly[uncovered[newly]]
        uncovered[newly] = False
        counts -= np.bincount(np.concatenate([cover.indices[cover.indptr[i]:cover.indptr[i + 1]] for i in newly]),
                              minlength=n)
    return np.asarray(chosen, dtype=np.int64)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--epsilon", type=float, nargs="+", default=[8.0, 4.0, 2.0], help="[m] (default 8 4 2)")
    p.add_argument("--futures", type=int, help="the first N training futures (default all)")
    args = p.parse_args()
    import scenarios
    from scenarios.embedded import default_dataroot

    root, version = default_dataroot()
    source = scenarios.NuScenesSource(dataroot=root, version=version, split="train")
    tokens = list(source.tokens)[: args.futures]
    futures = np.stack([f for f in (source.scene(t).future_xy for t in tokens) if f is not None]).astype(np.float32)
    print(f"{len(futures)} training futures")
    for eps in args.epsilon:
        t0 = time.perf_counter()
        ours = greedy_cover(futures, eps)
        t1 = time.perf_counter()
        reference = textbook_cover(futures, eps)
        t2 = time.perf_counter()
        print(f"epsilon {eps:g} m: {len(ours)} trajectories, greedy_cover {t1 - t0:.2f} s, textbook {t2 - t1:.2f} s, "
              f"ratio {(t1 - t0) / (t2 - t1):.2f}x, the same cover: {np.array_equal(ours, reference)}")


if __name__ == "__main__":
    main()
