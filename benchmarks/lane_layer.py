"""What a lanes layer drawn once per road network would save per replan: the raster against the raster without its
lanes plus a crop-and-rotate of a kept world-aligned layer, on highway-env Scenes (closed loop's replans).

A lanes layer kept per episode (issue 23: "draw the raster's static map layer once per episode and only the agents
at each replan") would still pay, at each replan, the rotation of the kept world-aligned layer into the agent frame
(the devkit's bilinear `cv2.warpAffine`, here straight into the raster's 500 x 500 rather than the devkit's 800 x
800) on top of everything the raster draws besides its lanes (map polygons, agents). This times both against the
raster itself (simeval.representations.rasterize, which draws the lanes per replan and samples only the pixels
near them). The bound leaves out what the kept layer would add: lane colours are the lane's heading relative to
the agent's (the devkit's `color_by_yaw`), so they change with every replan's yaw and would have to be re-coloured
per pixel; uint8 leaves out the devkit's fractional colours (float32 keeps them).

Measured 2026-12-24 at load 9.5 (docs/results.md, "Closed-loop harness speed"): the raster without its lanes plus
the float32 rotation of a kept layer is 1.03 x the raster on highway-fast-v0, 1.00 x on merge-v0 and 0.78 x on
roundabout-v0 (0.97-1.02 and 0.85 in an earlier run), before any re-colouring: a kept lanes layer saves nothing on
straight roads, the raster's lanes costing about what the rotation alone would.

    python benchmarks/lane_layer.py [--envs highway-fast-v0 merge-v0 roundabout-v0] [--replans 16] [--repeat 3]
                                    [--threads N]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

STEPS_PER_REPLAN = 5  # 2 Hz at highway-env's 10 Hz policy steps: the default replanning rate


def replan_scenes(env_name: str, seeds: int, replans: int) -> list:
    """The ego's Scenes at `replans` replans of each of `seeds` episodes (IDM drives, as in closed_loop.py)."""
    from scenarios.highway import SceneTracker, ego_to_idm, make_env

    env = make_env(env_name)
    scenes = []
    for seed in range(seeds):
        env.reset(seed=seed)
        ego_to_idm(env)
        tracker = SceneTracker(env)
        tracker.observe()
        for k in range(replans * STEPS_PER_REPLAN):
            if k % STEPS_PER_REPLAN == 0:
                scenes.append(tracker.scene())
            _, _, term, trunc, _ = env.step(np.zeros(2, dtype=np.float32))
            tracker.observe()
            if term or trunc:
                break
    env.close()
    return scenes


def rotate_kept_layer(scene, layer: np.ndarray) -> np.ndarray:
    """The kept world-aligned layer (the devkit's canvas around the agent) rotated into the raster of `scene`."""
    import cv2

    from simeval.representations import DEFAULT_CONFIG
    from simeval.representations.raster import _Frame

    frame = _Frame(scene.pose, DEFAULT_CONFIG)
    matrix = cv2.getRotationMatrix2D((frame.half, frame.half), frame.angle_deg, 1)
    matrix[0, 2] -= frame.half - frame.agent_col  # the devkit's column crop, folded into the warp
    return cv2.warpAffine(layer, matrix, (frame.cols, frame.rows), flags=cv2.INTER_LINEAR)


def main() -> None:
    import cv2

    from simeval.representations import DEFAULT_CONFIG, rasterize

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["highway-fast-v0", "merge-v0", "roundabout-v0"])
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--replans", type=int, default=16)
    p.add_argument("--repeat", type=int, default=3, help="passes over the Scenes; the fastest is kept for each")
    p.add_argument("--threads", type=int, help="cv2.setNumThreads (default: OpenCV's own)")
    args = p.parse_args()
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    side = int(DEFAULT_CONFIG.patch_side_m / DEFAULT_CONFIG.resolution_m_per_px)
    layers = {"uint8": np.zeros((side, side, 3), np.uint8), "float32": np.zeros((side, side, 3), np.float32)}
    print(f"load average {os.getloadavg()[0]:.1f}; [ms] per replan, fastest of {args.repeat} passes")
    for env_name in args.envs:
        scenes = replan_scenes(env_name, args.seeds, args.replans)
        no_lanes = [dataclasses.replace(s, nearby_lanes=()) for s in scenes]
        steps = {"raster": (rasterize, scenes), "raster without lanes": (rasterize, no_lanes)}
        steps.update({f"rotate a kept {k} layer": (lambda s, layer=layer: rotate_kept_layer(s, layer), scenes)
                      for k, layer in layers.items()})
        best = dict.fromkeys(steps, np.inf)
        for fn, items in steps.values():
            fn(items[0])  # warm-up: lazy imports, the raster's canvases
        for _ in range(args.repeat):
            for name, (fn, items) in steps.items():
                t0 = time.perf_counter()
                for scene in items:
                    fn(scene)
                best[name] = min(best[name], (time.perf_counter() - t0) / len(items))
        kept = best["raster without lanes"] + best["rotate a kept float32 layer"]
        print(f"{env_name} ({len(scenes)} replans): " + ", ".join(f"{k} {1e3 * v:.2f}" for k, v in best.items())
              + f"; lanes in the raster {1e3 * (best['raster'] - best['raster without lanes']):.2f}; a kept float32 "
              f"layer at best {1e3 * kept:.2f} ({kept / best['raster']:.2f} x the raster, before re-colouring)")


if __name__ == "__main__":
    main()
