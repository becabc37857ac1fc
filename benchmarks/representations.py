"""Speed of the representations on synthetic scenes: Bézier fits/s, prompts/s and rasters/s on this machine.

    python benchmarks/representations.py [--scenes 200] [--seed 0]

Synthetic scenes look like busy nuScenes samples: 12 lanes of 60 m at 1 m
(curved), 20 other agents with 2 s of history, drivable area, a crossing and a
walkway; the target has a current lane and two outgoing lanes.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from simeval.geometry import fit_cubic_bezier
from simeval.representations import RasterConfig, bezier_prompt, discretized_prompt, rasterize
from simeval.scene import Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent


def synthetic_scene(rng: np.random.Generator) -> Scene:
    """One busy scene in the agent frame."""
    lanes = []
    for k in range(12):
        s = np.arange(0.0, 61.0)
        heading = rng.uniform(0, 2 * np.pi)
        curvature = rng.uniform(-0.02, 0.02)  # [1/m]
        ang = heading + curvature * s
        start = rng.uniform(-20, 20, 2)
        pts = start + np.cumsum(np.stack([np.cos(ang), np.sin(ang)], 1), axis=0)
        lanes.append(Lane(f"lane{k}", pts, yaw_rad=ang))
    agents = tuple(OtherAgent("vehicle.car" if i % 3 else "human.pedestrian.adult", rng.uniform(-20, 30, 2),
                              rng.uniform(-np.pi, np.pi), 4.5, 1.9, past_xy=rng.uniform(-20, 30, (4, 2)),
                              past_yaw_rad=rng.uniform(-np.pi, np.pi, 4)) for i in range(20))
    square = lambda x0, y0, x1, y1: np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], dtype=float)
    layers = MapLayers(drivable_area=[square(-8, -15, 8, 45), square(-30, 5, 30, 15)],
                       ped_crossings=[square(-8, 2, 8, 5)], walkways=[square(-12, -15, -8, 45)])
    target = TargetAgent("vehicle.car", 8.0, 0.3, 0.05, 4.5, 1.9, past_xy=[(0, -16), (0, -12), (0, -8), (0, -4)])
    return Scene(target, Pose(*rng.uniform(0, 2000, 2), rng.uniform(-np.pi, np.pi)), current_lane=lanes[0],
                 outgoing_lanes=(lanes[1], lanes[2]), nearby_lanes=tuple(lanes), agents=agents, map=layers)


def rate(fn, items, min_seconds: float = 1.0) -> float:
    """Calls per second of fn over items, repeating the pass until min_seconds have gone by."""
    done, start = 0, time.perf_counter()
    while True:
        for item in items:
            fn(item)
        done += len(items)
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return done / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200, help="synthetic scenes (default 200)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    scenes = [synthetic_scene(rng) for _ in range(args.scenes)]
    lanes = [lane.points for s in scenes for lane in s.nearby_lanes]
    crisp = RasterConfig(devkit_resampling=False)
    rows = [
        ("Bézier fits/s, closed form (60 m lanes)", rate(fit_cubic_bezier, lanes)),
        ("Bézier fits/s, refine=True", rate(lambda p: fit_cubic_bezier(p, refine=True), lanes[:300])),
        ("Bézier prompts/s (3 lanes, closed form)", rate(bezier_prompt, scenes)),
        ("discretized prompts/s (3 lanes)", rate(discretized_prompt, scenes)),
        ("rasters/s (500x500, 12 lanes, 21 agents), default", rate(rasterize, scenes)),
        ("rasters/s, crisp (devkit_resampling=False)", rate(lambda s: rasterize(s, crisp), scenes)),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value:10.0f}")


if __name__ == "__main__":
    main()
