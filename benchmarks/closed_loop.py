"""Closed-loop harness cost: Scene + raster + prompt per policy step as a ratio of highway-env's own step time,
the predictor's time per step, and episodes per minute for 1 and N worker processes.

    python benchmarks/closed_loop.py [--env highway-fast-v0] [--steps 60] [--episodes 6] [--workers 2] [--model cv]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

REPLAN_HZ = 2.0  # simeval highway's default --replan-hz

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def per_step_costs(env_name: str, steps: int, model: str | None) -> dict[str, float]:
    """Mean seconds per policy step of: env.step, Scene, raster, prompt (and the model's predict)."""
    from scenarios.highway import SceneTracker, ego_to_idm, make_env
    from simeval.representations import bezier_prompt, rasterize

    env = make_env(env_name)
    env.reset(seed=0)
    ego_to_idm(env)  # IDM drives so the episode lasts; the harness cost does not depend on who drives
    tracker = SceneTracker(env)
    predictor = None
    if model:
        from simeval.app.zoo import load_predictor

        predictor = load_predictor(model)
    t = {"env_step": 0.0, "scene": 0.0, "raster": 0.0, "prompt": 0.0, "predict": 0.0}
    n = 0
    action = np.zeros(2, dtype=np.float32)
    for _ in range(steps):
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(action)
        t1 = time.perf_counter()
        tracker.observe()
        scene = tracker.scene()
        t2 = time.perf_counter()
        rasterize(scene)
        t3 = time.perf_counter()
        bezier_prompt(scene)
        t4 = time.perf_counter()
        if predictor is not None:
            predictor.predict([scene])
        t5 = time.perf_counter()
        for k, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            t[k] += dt
        n += 1
        if term or trunc:
            env.reset(seed=n)
            ego_to_idm(env)
    return {k: v / n for k, v in t.items()}


def episodes_per_minute(env_name: str, episodes: int, workers: int, policy: str) -> float:
    from simeval.app.episodes import EpisodeSpec
    from simeval.app.runs import run_episodes

    specs = [EpisodeSpec(policy, env=env_name, seed=s) for s in range(episodes)]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rows = run_episodes(specs, Path(tmp) / "episodes.jsonl", workers=workers, progress=False)
        wall = time.perf_counter() - t0
    errors = [r for r in rows if r.get("error")]
    if errors:
        raise RuntimeError(f"{len(errors)} benchmark episodes failed, e.g. {errors[0]['error']}")
    return episodes / wall * 60.0


def main() -> None:
    from scenarios.highway import POLICY_HZ

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="highway-fast-v0")
    p.add_argument("--steps", type=int, default=60, help="policy steps timed for the per-step costs")
    p.add_argument("--episodes", type=int, default=6, help="episodes per episodes/minute measurement")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--model", default="cv", help="predictor driven in the episodes/minute runs (and timed per step)")
    args = p.parse_args()

    c = per_step_costs(args.env, args.steps, args.model)
    # Scenes are built every 0.1 s step (the metrics need them); raster + prompt only at replanning steps
    replans_per_step = REPLAN_HZ / POLICY_HZ
    harness = c["scene"] + replans_per_step * (c["raster"] + c["prompt"])
    print(f"{args.env}: per policy step (0.1 s simulated, one substep at 10 Hz), mean of {args.steps} steps")
    print(f"  highway-env step          {1e3 * c['env_step']:8.2f} ms")
    print(f"  Scene                     {1e3 * c['scene']:8.2f} ms")
    print(f"  raster                    {1e3 * c['raster']:8.2f} ms")
    print(f"  prompt                    {1e3 * c['prompt']:8.2f} ms")
    print(f"  harness (Scene + raster and prompt at {REPLAN_HZ:g} of {POLICY_HZ} Hz) / highway-env step = "
          f"{harness / c['env_step']:.2f}")
    print(f"  {args.model} predict             {1e3 * c['predict']:8.2f} ms")
    for w in sorted({1, args.workers}):
        epm = episodes_per_minute(args.env, args.episodes, w, args.model)
        print(f"  episodes/minute ({args.model}, {w} worker{'s' if w > 1 else ''}): {epm:.1f}")


if __name__ == "__main__":
    main()
