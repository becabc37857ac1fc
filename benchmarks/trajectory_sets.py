"""The greedy cover of `predictors.trajectory_sets` against the textbook one (every pair's distance at every step),
on the training futures of the embedded dataset, the two in one process.

    SIMEVAL_HOME=... python benchmarks/trajectory_sets.py [--epsilon 8 4 2] [--futures N]

For each epsilon: the seconds of `greedy_cover` (the last step's distance first, every step only for the pairs it
leaves within epsilon) and of `greedy_cover(..., pruned=False)` (every pair at every step), their ratio, and
whether the two chose the same trajectories in the same order.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from predictors.trajectory_sets import greedy_cover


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
        reference = greedy_cover(futures, eps, pruned=False)
        t2 = time.perf_counter()
        print(f"epsilon {eps:g} m: {len(ours)} trajectories, greedy_cover {t1 - t0:.2f} s, textbook {t2 - t1:.2f} s, "
              f"ratio {(t1 - t0) / (t2 - t1):.2f}x, the same cover: {np.array_equal(ours, reference)}")


if __name__ == "__main__":
    main()
