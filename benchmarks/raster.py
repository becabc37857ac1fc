"""Our raster against the devkit's on the same tokens: rasters/s of each, their ratio and pixel agreement.

    python benchmarks/raster.py [--dataroot DIR] [--tokens 50] [--split train] [--repeat 3] [--threads N]

Ours counts scene building from the devkit tables (`NuScenesSource.scene(token)`)
plus `rasterize`, in both drawing modes (default devkit_resampling, and crisp);
the devkit's is `InputRepresentation(StaticLayerRasterizer, AgentBoxesWithFadedHistory,
Rasterizer).make_input_representation`. Without --dataroot a small dataset is
generated into a temporary folder first (not timed).

Both sides are warmed up on the first token (map indexes, lazy imports, the raster's
canvases), untimed. Each of --repeat passes times the devkit over the tokens, then our
scenes, crisp and default rasters, and the fastest pass is kept for each step, so that a
burst of load from other processes counts less and falls on both sides. Our scenes come
from a fresh NuScenesSource in every pass, so its per-sample and per-lane caches start
cold each time. Rates are wall-clock; "x devkit (cpu)" is the same ratio in process CPU
time (all threads), which other processes disturb less. The load average is printed too.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", help="nuScenes(-format) dataroot (default: generate 8 scenes into a temp folder)")
    parser.add_argument("--version", help="version folder (default: the one found)")
    parser.add_argument("--split", default="train", help="prediction split to draw tokens from (default train)")
    parser.add_argument("--tokens", type=int, default=50, help="tokens to time (default 50, spread over the split)")
    parser.add_argument("--repeat", type=int, default=3, help="passes over the tokens, the fastest kept for each step (default 3)")
    parser.add_argument("--threads", type=int, help="OpenCV threads of both sides (default: OpenCV's, one per core; "
                        "1 compares them per core: the devkit's cv2.warpAffine of its 800 x 800 canvases is the "
                        "one step that runs on several)")
    args = parser.parse_args()

    import cv2

    if args.threads is not None:
        cv2.setNumThreads(args.threads)

    from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
    from nuscenes.prediction.input_representation.combinators import Rasterizer
    from nuscenes.prediction.input_representation.interface import InputRepresentation
    from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer

    from scenarios.nuscenes import NuScenesSource
    from simeval.representations import RasterConfig, rasterize

    tmp = None
    dataroot = args.dataroot
    if dataroot is None:
        from scenarios.embedded.generate import generate_dataset
        tmp = tempfile.TemporaryDirectory()
        dataroot = generate_dataset(Path(tmp.name) / "dataroot", scenes=8, seed=0)
    source = NuScenesSource(dataroot, args.version, split=args.split)
    tokens = source.tokens[:: max(1, len(source.tokens) // args.tokens)][: args.tokens]
    devkit = InputRepresentation(StaticLayerRasterizer(source.helper),
                                 AgentBoxesWithFadedHistory(source.helper, seconds_of_history=2), Rasterizer())
    crisp_config = RasterConfig(devkit_resampling=False)
    load_before = os.getloadavg()[0]

    def fresh_source() -> NuScenesSource:
        """A new source on the same tables, warmed on the first token (its map index, the raster's canvases)."""
        fresh = NuScenesSource(dataroot, args.version, split=args.split)
        first = fresh.scene(tokens[0])
        rasterize(first)
        rasterize(first, crisp_config)
        return fresh

    devkit.make_input_representation(*tokens[0].split("_"))

    # Pass after pass, each pass timing the devkit, then our scenes, crisp and default rasters over all
    # tokens, so that a burst of load from other processes falls on both sides; per step the fastest pass is
    # kept. (Interleaving token by token would let the devkit's 15 MB canvases evict ours from the caches
    # before every raster, which a pipeline of our own steps does not see.)
    steps = ("devkit", "scene", "crisp", "default")
    wall = {k: float("inf") for k in steps}
    cpu = {k: float("inf") for k in steps}

    def timed(step: str, fn, items: list) -> list:
        start, start_cpu = time.perf_counter(), time.process_time()
        out = [fn(item) for item in items]
        wall[step] = min(wall[step], time.perf_counter() - start)
        cpu[step] = min(cpu[step], time.process_time() - start_cpu)
        return out

    for _ in range(max(1, args.repeat)):
        theirs = timed("devkit", lambda tok: devkit.make_input_representation(*tok.split("_")), tokens)
        scenes = timed("scene", fresh_source().scene, tokens)
        crisp = timed("crisp", lambda scene: rasterize(scene, crisp_config), scenes)
        exact = timed("default", rasterize, scenes)
    t_devkit, t_scene, t_crisp, t_exact = (wall[k] for k in steps)
    c_devkit, c_scene, c_crisp, c_exact = (cpu[k] for k in steps)

    n = len(tokens)
    agree = lambda ours: np.array([(a == b).all(axis=2).mean() for a, b in zip(ours, theirs)])
    rows = [
        ("devkit make_input_representation", t_devkit, c_devkit, None),
        ("ours: scene + rasterize (crisp)", t_scene + t_crisp, c_scene + c_crisp, agree(crisp)),
        ("ours: scene + rasterize (default, resampled)", t_scene + t_exact, c_scene + c_exact, agree(exact)),
        ("ours: rasterize only (default, resampled)", t_exact, c_exact, None),
        ("ours: rasterize only (crisp)", t_crisp, c_crisp, None),
        ("ours: NuScenesSource.scene only", t_scene, c_scene, None),
    ]
    print(f"{n} tokens of {source.dataroot} ({source.version}, split {args.split}), fastest of {args.repeat} passes; "
          f"load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after on {os.cpu_count()} cores; "
          f"OpenCV threads {cv2.getNumThreads()}")
    print(f"{'':<45}{'rasters/s':>10}{'x devkit':>10}{'x devkit (cpu)':>16}{'pixels equal: mean':>20}{'min':>8}")
    for name, wall, cpu, eq in rows:
        tail = f"{eq.mean():>20.4%}{eq.min():>8.2%}" if eq is not None else ""
        print(f"{name:<45}{n / wall:>10.1f}{t_devkit / wall:>10.1f}{c_devkit / cpu:>16.1f}{tail}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
