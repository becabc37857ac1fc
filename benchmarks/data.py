"""Embedded-dataset generation time and NuScenesSource scene building speed.

    python benchmarks/data.py [--scenes N] [--workers 2] [--dataroot DIR --split val --tokens 300]

Generates the dataset (default size unless --scenes) into a temporary folder and prints wall and CPU
seconds, the simulation's per-step cost and the prediction tokens per split; then builds --tokens Scenes
(spread over the split) from it, or from --dataroot when given, and prints scenes/s (first pass, cold
per-map caches except the index; second pass, warm).
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, help="scenes to generate (default: the embedded default)")
    parser.add_argument("--workers", type=int, default=2, help="processes for the simulation logs (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dataroot", help="time scene building on this dataroot instead of the generated one")
    parser.add_argument("--version", help="version folder of --dataroot")
    parser.add_argument("--split", default="val", help="split whose tokens are built (default val)")
    parser.add_argument("--tokens", type=int, default=300, help="scenes to build (default 300)")
    args = parser.parse_args()

    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    from scenarios.embedded.generate import DEFAULT_SCENES, dataset_digest, generate_dataset
    from scenarios.nuscenes import NuScenesSource

    with tempfile.TemporaryDirectory(prefix="simeval-bench-") as tmp:
        dataroot = args.dataroot
        if dataroot is None:
            out = Path(tmp) / "dataroot"
            wall, cpu = time.perf_counter(), _cpu_s()
            generate_dataset(out, scenes=args.scenes, seed=args.seed, workers=args.workers)
            wall, cpu = time.perf_counter() - wall, _cpu_s() - cpu
            size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
            print(f"generated {args.scenes or DEFAULT_SCENES} scenes (seed {args.seed}, {args.workers} workers) in "
                  f"{wall:.1f} s wall, {cpu:.1f} s CPU; {size_mb:.1f} MB; sha256 {dataset_digest(out)[:16]}")
            for split in ("train", "train_val", "val", "mini_train", "mini_val"):
                print(f"  {split:<10} {len(get_prediction_challenge_split(split, str(out))):>6} prediction tokens")
            dataroot = str(out)
        source = NuScenesSource(dataroot, version=args.version, split=args.split)
        step = max(1, len(source.tokens) // max(1, args.tokens))
        tokens = source.tokens[::step][: args.tokens]
        source.scene(tokens[0])  # builds the per-map index (once per map)
        for label in ("first pass", "second pass"):
            wall, cpu = time.perf_counter(), _cpu_s()
            for tok in tokens:
                source.scene(tok)
            wall, cpu = time.perf_counter() - wall, _cpu_s() - cpu
            print(f"scene building, {label}: {len(tokens)} scenes, {len(tokens) / wall:.0f} scenes/s wall, "
                  f"{len(tokens) / cpu:.0f} scenes/s CPU")


if __name__ == "__main__":
    main()
