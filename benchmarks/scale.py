"""Scaling of the executors (simeval.app.executors) on this machine, as ratios within one run.

- closed loop: highway-env episodes/minute with 1 and 2 workers on each backend, for a learned model (`--model
  text`: the default profile's MiniLM text encoder; `--model joint`: that and its EfficientNet-Lite0 on the
  raster; each trained for seconds here, the encoders as the default profile builds them) and for cv (physics:
  the harness alone);
- open loop: samples/s of the learned model's prediction in token batches with 1 and 2 workers per backend;
- batching: samples/s of one predictor.predict call of the learned model on 1, 4 and 16 scenes, as a vectorised
  env step would call it.

The learned model runs without its frozen-feature cache (`uncached`), else a second run of the same seeds would
read the first run's embeddings. The process pool's startup (forkserver, workers, each loading the predictor)
is part of its wall time, as in a run; Ray actors outlive a `map` (one executor per command), so they are
warmed by one task per worker first (the cluster itself is started once, before any timing). Batched predict
is the best of 3 timings (other jobs on the machine add noise, never speed).

    python benchmarks/scale.py [--model text|joint] [--episodes 4] [--max-steps 60] [--samples 48]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# the workers (forkserver processes, Ray actors) import this module by name (`uncached`): the repository root on
# their path, and on ours when run as `python benchmarks/scale.py`
ROOT = str(Path(__file__).resolve().parents[1])
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, os.environ.get("PYTHONPATH")) if p)
sys.path.insert(0, ROOT)
os.environ.setdefault("HF_HUB_OFFLINE", "1")

VERSION = "v1.0-trainval"
RUNS = (("local", 1), ("processes", 2), ("ray", 1), ("ray", 2))  # processes with 1 worker is the local run
BATCHES = (1, 4, 16)


def uncached(checkpoint: str, batch_size: int = 64, **_) -> object:
    """The checkpoint's predictor without the frozen-feature cache (an import-path factory the workers load)."""
    from predictors.models import load_checkpoint

    return load_checkpoint(checkpoint, batch_size=batch_size, use_cache=False)


MODEL = f"{__name__ if __name__ != '__main__' else 'benchmarks.scale'}:uncached"


def tiny_checkpoint(model: str, dataroot: Path, out: Path) -> Path:
    """A `model` checkpoint of the default profile's architecture trained for one epoch on 32 samples (a joint
    model's parts too, into the cache folder, which main points at a temporary one)."""
    import predictors.train as T
    from simeval.app import zoo

    saved = T.PROFILES["default"]
    tiny = T.TrainConfig(epochs=1, batch_size=16, lr=3e-3, max_train=32, max_val=8)
    T.PROFILES["default"] = replace(saved, train={**saved.train, "image": tiny, "text": tiny, "joint": tiny})
    try:
        return zoo.train_model(model, dataroot=dataroot, version=VERSION, out=out, progress=False)
    finally:
        T.PROFILES["default"] = saved


def episodes_per_minute(policy: str, checkpoint: str | None, episodes: int, max_steps: int, backend: str,
                        workers: int) -> float:
    from simeval.app.episodes import EpisodeSpec
    from simeval.app.executors import make_executor
    from simeval.app.request import ModelRequest
    from simeval.app.runs import run_episodes

    request = ModelRequest(policy, checkpoint=checkpoint)
    specs = [EpisodeSpec(request, seed=s, max_steps=max_steps) for s in range(episodes)]
    with tempfile.TemporaryDirectory() as tmp, make_executor(backend, workers) as executor:
        if backend == "ray":  # actors start and load the predictor once per command: not per map
            warm = [EpisodeSpec(request, seed=episodes + s, max_steps=2) for s in range(workers)]
            run_episodes(warm, Path(tmp) / "warm.jsonl", executor, progress=False)
        t0 = time.perf_counter()
        rows = run_episodes(specs, Path(tmp) / "episodes.jsonl", executor, progress=False)
        wall = time.perf_counter() - t0
    errors = [r for r in rows if r.get("error")]
    if errors:
        raise RuntimeError(f"{len(errors)} benchmark episodes failed, e.g. {errors[0]['error']}")
    return episodes / wall * 60.0


def open_loop_samples_per_s(checkpoint: str, scenes: list, batch_size: int, backend: str, workers: int) -> float:
    from simeval.app.commands.nuscenes import BatchPrediction
    from simeval.app.table_i import Row
    from simeval.app.executors import make_executor
    from simeval.app.request import ModelRequest

    predict = BatchPrediction(Row(MODEL, MODEL), ModelRequest(MODEL, checkpoint=checkpoint, device="cpu", batch_size=batch_size))
    batches = [scenes[s:s + batch_size] for s in range(0, len(scenes), batch_size)]
    with make_executor(backend, workers) as executor:
        if backend == "ray":  # as for episodes: warm actors
            list(executor.map_or_raise(predict, [scenes[:1]] * executor.workers))
        t0 = time.perf_counter()
        n = sum(len(p) for p in executor.map_or_raise(predict, batches))
        return n / (time.perf_counter() - t0)


def batched_samples_per_s(checkpoint: str, scenes: list, batch: int, repeats: int) -> float:
    predictor = uncached(checkpoint)
    predictor.predict(scenes[:batch])  # warm-up (first call allocates)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        done = 0
        for r in range(repeats):
            start = (r * batch) % max(1, len(scenes) - batch)
            done += len(predictor.predict(scenes[start:start + batch]))
        best = min(best, time.perf_counter() - t0)
    return done / best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=("text", "joint"), default="text", help="the learned model (default text)")
    p.add_argument("--episodes", type=int, default=4, help="episodes per episodes/minute measurement")
    p.add_argument("--max-steps", type=int, default=60, help="0.1 s steps per episode at most")
    p.add_argument("--samples", type=int, default=48, help="open-loop samples per measurement")
    p.add_argument("--batch-size", type=int, default=8, help="open-loop tokens per task")
    args = p.parse_args()

    import ray
    import torch

    from scenarios import NuScenesSource
    from scenarios.embedded.generate import generate_dataset

    print(f"{os.cpu_count()} CPU cores, torch {torch.__version__}, ray {ray.__version__}; load average before: "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["SIMEVAL_HOME"] = str(Path(tmp) / "home")  # the tiny parts, features and sets: not the user's cache
        root = generate_dataset(Path(tmp) / "dataroot", scenes=16, seed=0)
        with contextlib.redirect_stdout(io.StringIO()):
            ckpt = str(tiny_checkpoint(args.model, root, Path(tmp) / args.model))
        source = NuScenesSource(dataroot=root, version=VERSION, split="val")
        scenes = [source.scene(t) for t in source.tokens[: max(args.samples, max(BATCHES) * 2)]]
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            print(f"\nclosed loop, highway-fast-v0, {args.episodes} episodes of at most {args.max_steps} steps [episodes/min]")
            print(f"  {'backend':10s} {'workers':>7s} {args.model:>8s} {'cv':>8s}")
            base = {}
            for backend, workers in RUNS:
                learned = episodes_per_minute(MODEL, ckpt, args.episodes, args.max_steps, backend, workers)
                cv = episodes_per_minute("cv", None, args.episodes, args.max_steps, backend, workers)
                base.setdefault(backend, (learned, cv))
                ref = base["local"] if backend != "ray" else base["ray"]
                print(f"  {backend:10s} {workers:7d} {learned:8.1f} {cv:8.1f}   x{learned / base['local'][0]:.2f} {args.model}, "
                      f"x{cv / base['local'][1]:.2f} cv vs local; x{learned / ref[0]:.2f} {args.model} vs 1 {backend} worker")
            print(f"\nopen loop, {args.model} model, {len(scenes[:args.samples])} samples in batches of {args.batch_size} [samples/s]")
            first = {}
            for backend, workers in RUNS:
                rate = open_loop_samples_per_s(ckpt, scenes[:args.samples], args.batch_size, backend, workers)
                first.setdefault(backend, rate)
                one = first["local"] if backend != "ray" else first["ray"]
                print(f"  {backend:10s} {workers:7d} {rate:8.1f}   x{rate / first['local']:.2f} vs local, "
                      f"x{rate / one:.2f} vs 1 {backend} worker")
        finally:
            ray.shutdown()
        print(f"\nbatched predict ({args.model} model, one predict() call, this process) [samples/s]")
        single = None
        for batch in BATCHES:
            rate = batched_samples_per_s(ckpt, scenes, batch, repeats=max(2, 32 // batch))
            single = single or rate
            print(f"  batch {batch:3d} {rate:8.1f}   x{rate / single:.2f} vs batch 1")
    print(f"\nload average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
