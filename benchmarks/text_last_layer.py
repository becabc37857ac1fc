"""MiniLM's prompt features with the last layer at the CLS row only (`predictors.encoders.bert_cls_state`) against
the full pass, in one process on the real prompts of the embedded val split, the two alternating.

    SIMEVAL_HOME=... python benchmarks/text_last_layer.py [--prompts 96] [--prompt bezier] [--rounds 4]

Both run `TextEncoder.frozen_features` as the evaluation does (batches of 8 sorted by length, on torch's threads
as `batches_in_parallel` splits them); after a warm-up pass of each, every round times the full pass and the
CLS-row pass on the same prompts (each in turn first) and prints prompts/s both ways, their time ratio and the
largest difference between the two CLS embeddings; then the medians. Then the CPU time (`time.thread_time`, less
moved by other jobs than the wall time) of each batch of 8 on one torch thread, the two passes alternating batch
by batch, summed over the batches.
"""
from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch

from predictors.encoders import PROMPT_TYPES, TEXT_FEATURE_BATCH, TextEncoder, TextEncoderConfig, one_torch_thread
from predictors.inputs import prompt_function


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--prompts", type=int, default=96, help="embedded val tokens whose prompts are encoded (default 96)")
    p.add_argument("--prompt", choices=PROMPT_TYPES, default="bezier")
    p.add_argument("--rounds", type=int, default=4)
    a = p.parse_args()
    warnings.filterwarnings("ignore")
    from scenarios import NuScenesSource

    source = NuScenesSource(split="val")
    write = prompt_function(a.prompt)
    prompts = [write(source.scene(t)) for t in source.tokens[:a.prompts]]
    text = TextEncoder(TextEncoderConfig(frozen=True, prompt=a.prompt))
    tokens = [len(t) for t in text.tokenize(prompts)]
    print(f"{len(prompts)} {a.prompt} prompts of the embedded val split, {np.mean(tokens):.0f} tokens on average "
          f"({min(tokens)}..{max(tokens)}), {torch.get_num_threads()} torch threads")
    for cls_row_only in (False, True):  # warm-up: the first passes of a process allocate
        text._cls_row_only = cls_row_only
        text.frozen_features(prompts[:16])
    rates: dict[bool, list[float]] = {False: [], True: []}
    for round_ in range(a.rounds):
        out = {}
        for cls_row_only in (False, True) if round_ % 2 == 0 else (True, False):  # ABBA: a load's drift evens out
            text._cls_row_only = cls_row_only
            t0 = time.perf_counter()
            out[cls_row_only] = torch.stack(text.frozen_features(prompts))
            rates[cls_row_only].append(len(prompts) / (time.perf_counter() - t0))
        diff = float((out[True] - out[False]).abs().max())
        print(f"full pass {rates[False][-1]:5.2f} prompts/s, CLS row only {rates[True][-1]:5.2f} prompts/s: "
              f"time ratio new/old {rates[False][-1] / rates[True][-1]:.3f}, max |difference| {diff:.1e}", flush=True)
    ratio = np.median(np.array(rates[False]) / np.array(rates[True]))
    print(f"median of {a.rounds}: full pass {np.median(rates[False]):.2f} prompts/s, CLS row only "
          f"{np.median(rates[True]):.2f} prompts/s, time ratio new/old {ratio:.3f}")
    cpu = cpu_seconds_per_batch(text, prompts)
    print(f"CPU time on one torch thread, batches of {TEXT_FEATURE_BATCH} alternating: full pass {cpu[False]:.1f} s "
          f"({len(prompts) / cpu[False]:.2f} prompts/s), CLS row only {cpu[True]:.1f} s "
          f"({len(prompts) / cpu[True]:.2f} prompts/s): ratio new/old {cpu[True] / cpu[False]:.3f}")


def cpu_seconds_per_batch(text: TextEncoder, prompts: list[str]) -> dict[bool, float]:
    """CPU seconds of the full pass (False) and the CLS-row pass (True) over `prompts`' batches (sorted by length as
    frozen_features sorts them), on one torch thread, the two in turn first batch by batch."""
    ids = sorted(text.tokenize(prompts), key=len)
    spent = {False: 0.0, True: 0.0}
    with one_torch_thread(), torch.inference_mode():
        for n, start in enumerate(range(0, len(ids), TEXT_FEATURE_BATCH)):
            for cls_row_only in (False, True) if n % 2 == 0 else (True, False):
                text._cls_row_only = cls_row_only
                t0 = time.thread_time()
                text.encode_ids(ids[start:start + TEXT_FEATURE_BATCH])
                spent[cls_row_only] += time.thread_time() - t0
    return spent


if __name__ == "__main__":
    main()
