"""Speed of the representations on synthetic scenes: Bézier fits/s, prompts/s and rasters/s on this machine.

    python benchmarks/representations.py [--scenes 200] [--seed 0] [--val-tokens 400]

Synthetic scenes look like busy nuScenes samples: 12 lanes of 60 m at 1 m
(curved), 20 other agents with 2 s of history, drivable area, a crossing and a
walkway; the target has a current lane and two outgoing lanes.

Then the three fits of `fit_cubic_bezier` (refine=False, the default refine=None,
refine=True) on the prompt lanes of the embedded val split's first --val-tokens
tokens: fits/s, their ratio to the closed form and the per-lane maximum fit error
(p50, p99, max), the figures `simeval data stats` reports for the default fit.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from simeval.geometry import bezier_fit_error, fit_cubic_bezier
from simeval.representations import RasterConfig, bezier_prompt, discretized_prompt, prompt_lanes, rasterize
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
    parser.add_argument("--val-tokens", type=int, default=400, help="embedded val tokens whose prompt lanes are fitted "
                        "(default 400; 0 skips)")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    scenes = [synthetic_scene(rng) for _ in range(args.scenes)]
    lanes = [lane.points for s in scenes for lane in s.nearby_lanes]
    crisp = RasterConfig(devkit_resampling=False)
    rows = [
        ("Bézier fits/s, closed form (60 m lanes)", rate(fit_cubic_bezier, lanes)),
        ("Bézier fits/s, refine=True", rate(lambda p: fit_cubic_bezier(p, refine=True), lanes[:300])),
        ("Bézier prompts/s (3 lanes, default fit)", rate(bezier_prompt, scenes)),
        ("discretized prompts/s (3 lanes)", rate(discretized_prompt, scenes)),
        ("rasters/s (500x500, 12 lanes, 21 agents), default", rate(rasterize, scenes)),
        ("rasters/s, crisp (devkit_resampling=False)", rate(lambda s: rasterize(s, crisp), scenes)),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value:10.0f}")
    if args.val_tokens > 0:
        fits_on_val_lanes(args.val_tokens)


def fits_on_val_lanes(n_tokens: int) -> None:
    """fits/s and per-lane maximum error of each fit on the prompt lanes of the embedded val split."""
    from scenarios import NuScenesSource

    source = NuScenesSource(split="val")
    lanes = []
    for token in source.tokens[:n_tokens]:
        current, outgoing = prompt_lanes(source.scene(token))
        lanes += ([current] if current is not None else []) + outgoing
    print(f"\n{len(lanes)} prompt lanes of {min(n_tokens, len(source.tokens))} embedded val tokens")
    closed = None
    for refine in (False, None, True):
        fit = (lambda p, refine=refine: fit_cubic_bezier(p, refine=refine))
        per_s = rate(fit, lanes)
        closed = closed or per_s
        err = np.array([bezier_fit_error(p, fit(p))[0] for p in lanes])
        print(f"refine={str(refine):<5}  {per_s:8.0f} fits/s  ({closed / per_s:4.1f}x the closed form's time)  "
              f"max error per lane: p50 {np.percentile(err, 50):.3f} m, p99 {np.percentile(err, 99):.3f} m, "
              f"max {err.max():.3f} m")


if __name__ == "__main__":
    main()
