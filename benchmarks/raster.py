"""Our raster against the devkit's on the same tokens: rasters/s of each, their ratio and pixel agreement.

    python benchmarks/raster.py [--dataroot DIR] [--tokens 50] [--split train]

Ours counts scene building from the devkit tables (`NuScenesSource.scene(token)`)
plus `rasterize`, in both drawing modes (default devkit_resampling, and crisp);
the devkit's is `InputRepresentation(StaticLayerRasterizer, AgentBoxesWithFadedHistory,
Rasterizer).make_input_representation`. Without --dataroot a small dataset is
generated into a temporary folder first (not timed).
"""
from __future__ import annotations

import argparse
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
    args = parser.parse_args()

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
    # warm up both (map indexes, lazy imports) on the first token, untimed
    source.scene(tokens[0])
    devkit.make_input_representation(*tokens[0].split("_"))

    def timed(fn):
        start = time.perf_counter()
        out = [fn(tok) for tok in tokens]
        return out, time.perf_counter() - start

    theirs, t_devkit = timed(lambda tok: devkit.make_input_representation(*tok.split("_")))
    scenes, t_scene = timed(source.scene)
    start = time.perf_counter()
    crisp = [rasterize(s, crisp_config) for s in scenes]
    t_crisp = time.perf_counter() - start
    start = time.perf_counter()
    exact = [rasterize(s) for s in scenes]
    t_exact = time.perf_counter() - start

    n = len(tokens)
    agree = lambda ours: np.array([(a == b).all(axis=2).mean() for a, b in zip(ours, theirs)])
    rows = [
        ("devkit make_input_representation", n / t_devkit, 1.0, None),
        ("ours: scene + rasterize (crisp)", n / (t_scene + t_crisp), t_devkit / (t_scene + t_crisp), agree(crisp)),
        ("ours: scene + rasterize (default, resampled)", n / (t_scene + t_exact), t_devkit / (t_scene + t_exact), agree(exact)),
        ("ours: rasterize only (default, resampled)", n / t_exact, t_devkit / t_exact, None),
        ("ours: rasterize only (crisp)", n / t_crisp, t_devkit / t_crisp, None),
        ("ours: NuScenesSource.scene only", n / t_scene, t_devkit / t_scene, None),
    ]
    print(f"{n} tokens of {source.dataroot} ({source.version}, split {args.split})")
    print(f"{'':<45}{'rasters/s':>10}{'x devkit':>10}{'pixels equal: mean':>20}{'min':>8}")
    for name, rate, ratio, eq in rows:
        tail = f"{eq.mean():>20.4%}{eq.min():>8.2%}" if eq is not None else ""
        print(f"{name:<45}{rate:>10.1f}{ratio:>10.1f}{tail}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
