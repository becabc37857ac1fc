"""Frozen features one batch after another (torch's intra-op threads splitting each operation) against the batches
on threads of one intra-op thread each (`predictors.encoders.batches_in_parallel`), in one process on the same
inputs: MiniLM's prompt features and EfficientNet-Lite0's frozen blocks.

    python benchmarks/feature_threads.py [--rounds 2]
"""
from __future__ import annotations

import argparse
import contextlib
import random
import time
import warnings

import numpy as np

import predictors.encoders as encoders
from predictors.encoders import ImageEncoder, ImageEncoderConfig, TextEncoder, TextEncoderConfig


@contextlib.contextmanager
def one_after_another(n_batches, device, one_thread_each=False):
    """The batches in order, each on every intra-op thread (what frozen_features did before)."""
    yield lambda fn, batches: [fn(b) for b in batches]


def _prompt(rng: random.Random) -> str:  # the length and digits of a Bézier prompt's lane lines
    return "\n".join(f"Lane {i}: " + " ".join(f"({rng.uniform(-50, 50):.2f}, {rng.uniform(-50, 50):.2f})"
                                              for _ in range(4)) for i in range(rng.randint(6, 9)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args()
    warnings.filterwarnings("ignore")
    text = TextEncoder(TextEncoderConfig(frozen=True))
    image = ImageEncoder(ImageEncoderConfig(model="efficientnet-lite0", image_size=128, frozen_blocks=15))
    rng = random.Random(1)
    prompts = [_prompt(rng) for _ in range(32)]
    rasters = list(np.random.default_rng(0).integers(0, 256, size=(128, 500, 500, 3), dtype=np.uint8))
    print(f"{len(prompts)} prompts of {np.mean([len(t) for t in text.tokenize(prompts)]):.0f} tokens on average, "
          f"{len(rasters)} rasters of 500 px")
    threaded = encoders.batches_in_parallel
    for _ in range(a.rounds):
        for name, run in (("one after another", one_after_another), ("on threads", threaded)):
            encoders.batches_in_parallel = run
            t0 = time.perf_counter()
            text.frozen_features(prompts)
            t1 = time.perf_counter()
            image.frozen_features(rasters)
            t2 = time.perf_counter()
            print(f"{name:>17}: MiniLM {len(prompts) / (t1 - t0):5.1f} prompts/s, "
                  f"EfficientNet-Lite0 {len(rasters) / (t2 - t1):4.0f} rasters/s", flush=True)
    encoders.batches_in_parallel = threaded


if __name__ == "__main__":
    main()
