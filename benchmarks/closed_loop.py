"""Closed-loop harness cost per 0.1 s policy step as a ratio of highway-env's own step time, the predictor's share,
episodes per minute in one process, on the default backend (processes: N workers started in the background, while
the caller runs episodes, once the work outweighs their start) and with the N workers started at once and waited
for, the pool's start itself, and
the speed-up of stepping M episodes together per worker (--envs-per-worker, one batched predict per replanning
step) over one at a time, in the same run.

What `simeval highway` does per step (simeval.app.episodes.drive_highway): record the state and copy what the
light metrics frame reads (SceneTracker.observe_frame, one read of every road user: "observe") at every step; the
episode's light frames are built once, in one pass, when the metrics first read them ("light frame", per episode);
the full Scene only at replanning steps, where a model that reads them (predictor.uses_image / uses_text) also
builds its raster and prompt; nuPlan's score once per episode. The raster and prompt are timed at every replan here, as for a model that uses both.

Each episodes/minute count runs in a fresh Python process that has imported the harness (as `simeval highway`
has), so 1 worker and N pay the same: the predictor's load, each seed's IDM expert, and for N the workers' start.
The pool's start (a map of trivial items on N workers started at once, in a fresh process) is what
simeval.app.executors.POOL_START_S stands for; with the 1-process rate it gives the break-even run length, the
episodes from which the default backend starts its workers.

Measured 2026-12-24 on the shared 2-core machine (docs/results.md, "Closed-loop harness speed", has the tables):
with each worker's load of the predictor counted (eighth session, idle, `--steps 0 --episodes 2 6 --envs-per-worker
1 --model joint --max-steps 40`): joint's break-even 16-25 episodes (1.6-2.0 s wall, 2.4-3.5 s CPU each, a 5 s
load), so 2 and 6 episodes run in the calling process (before: 6 started the workers, 0.60-0.65x); cv 1.10x /
1.09x at 2 / 6 episodes.
with the raster's lanes layer kept per thread while its segments and rotation repeat (32 of highway-fast-v0's 39
replans), harness / highway-env step with raster and prompt at 2 Hz 0.191 x (median of 5 runs at load 2.8-3.0,
20:34-20:35 UTC, alternated with 8905020's 0.325 x; every run under 0.20): the 0.25 x goal is met; left (medians):
the raster 0.070 x, the Scene 0.069 x, observe 0.016 x, nuPlan's score 0.014 x, the light frames 0.012 x, the
prompt 0.007 x.
Before that:
with the light frames deferred and built once per episode in one pass (SceneTracker.observe_frame), the history
recorded at replans and fewer calls per Scene, harness / highway-env step with raster and prompt at 2 Hz 0.257 x
(median of 5 runs at load 2.7-3.7, 20:17-20:19 UTC, alternated with 8905020's 0.346 x; 2.21 -> 1.84 ms per step;
0.253 x against 0.356 x in the set before): the 0.25 x goal is not met (2 of the 5 runs under it); left (medians):
the raster 0.133 x, the Scene 0.072 x, observe with the frame's state 0.017 x, nuPlan's score 0.013 x, the light
frames 0.011 x, the prompt 0.008 x.
Before that:
harness / highway-env step with raster and prompt 0.377 x at 2 Hz and 1.15 x at 10 Hz (medians of 3 runs at load
6.8-9.1, 16:51-16:53 UTC, alternated with d2500c2's 0.407 x and 1.31 x: the 0.25 x goal is not met); left at 2 Hz
(medians): the raster 0.135 x, the light frame 0.121 x, the Scene 0.074 x, the observation history 0.015 x,
nuPlan's score 0.013 x, the metrics update 0.008 x, the prompt 0.007 x. The raster's highway lanes are drawn as one
run per float32 colour (3 runs, not ~24), the Scene skips lanes out of the window's reach; every output the same.
Then (17:14-17:22, load 3.4-5.0, alternated with a60a0ba): the light frame 0.78 x of a60a0ba's per call on
highway-fast-v0 (0.76 x merge-v0, 0.87 x roundabout-v0; in one process, batch by batch), 0.107-0.114 -> 0.092-0.097 x
of the step at 2 Hz in this benchmark (the road users read and checked as one array, straight lanes' terms kept per
network, the ego's corners without broadcasting): the goal of half is not met, the whole ratio within noise.
Earlier that day: 1ad1446 0.45 x -> 0.39 x (nuPlan's score 2.2x cheaper), e2f5181 0.55 x -> 0.42 x (the Scene's
map built once per network); a lanes layer kept per road network would not make the raster cheaper
(benchmarks/lane_layer.py). At load 14-25: the default
backend ran 2 episodes in the calling process (the 1-process code itself), where the 2 workers started at once
(the default before) ran cv at 0.49 x of 1 process; the pool's start was 10.7-46.0 s at that load, 2-8x
POOL_START_S, and 6-episode runs that started workers lost to 1 process there. 13:22-14:27 at load 4-13, with the pool
started in the background while the caller runs episodes: cv, 6 episodes, default / 1 process, median of 3 runs
0.74 x (before, the caller waiting for the pool: 0.70 x of 5), the workers started at once 0.43-0.69 x: not shown.
On an idle machine (18:14-18:21, load 0.9-1.5, three runs): default / 1 process 1.01-1.33 x at 2 episodes (median
1.13), 1.20-1.37 x at 6 (1.32): the default never lost; the workers started at once lost at 2 (median 0.74 x).

    python benchmarks/closed_loop.py [--env highway-fast-v0] [--steps 300] [--replan-hz 2 5 10] [--episodes 6 24]
                                     [--workers N] [--model cv] [--checkpoint DIR] [--envs-per-worker 4] [--max-steps N]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

PARTS = ("env_step", "observe", "frame", "metrics", "scene", "raster", "prompt", "predict", "score")


def per_step_costs(env_name: str, steps: int, model: str | None, replan_every: int) -> dict[str, float]:
    """Mean seconds per policy step of each part of PARTS: those at replanning steps (scene, raster, prompt,
    predict) and once per episode (score) spread over all steps, as a run pays them."""
    from scenarios.highway import SceneTracker, ego_to_idm, make_env
    from simeval.closed_loop import MetricsAccumulator
    from simeval.representations import bezier_prompt, rasterize

    env = make_env(env_name)
    predictor = None
    if model:
        from simeval.app.zoo import load_predictor

        predictor = load_predictor(model)
    t = dict.fromkeys(PARTS, 0.0)
    action = np.zeros(2, dtype=np.float32)
    n, episode = 0, 0
    while n < steps:
        env.reset(seed=episode)
        ego_to_idm(env)  # IDM drives so the episode lasts; the harness cost does not depend on who drives
        tracker = SceneTracker(env)
        metrics = MetricsAccumulator(dt_s=0.1)
        metrics.start(tracker.observe_frame())
        for k in range(steps - n):
            marks = [time.perf_counter()]
            if k % replan_every == 0:  # what the policy reads before this step's action
                scene = tracker.scene()
                marks.append(time.perf_counter())
                rasterize(scene)
                marks.append(time.perf_counter())
                bezier_prompt(scene)
                marks.append(time.perf_counter())
                if predictor is not None:
                    predictor.predict([scene])
                marks.append(time.perf_counter())
                for part, a, b in zip(("scene", "raster", "prompt", "predict"), marks, marks[1:]):
                    t[part] += b - a
            t0 = time.perf_counter()
            _, _, term, trunc, _ = env.step(action)
            t1 = time.perf_counter()
            frame = tracker.observe_frame()  # the history, and the frame's state copied
            t2 = t3 = time.perf_counter()
            metrics.update(frame, collided=bool(env.unwrapped.vehicle.crashed))
            t4 = time.perf_counter()
            for part, dt in zip(("env_step", "observe", "frame", "metrics"), (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                t[part] += dt
            n += 1
            if term or trunc:
                break
        t0 = time.perf_counter()
        metrics.frames  # noqa: B018 -- the episode's light frames built in one pass (what `result` would do first)
        t1 = time.perf_counter()
        metrics.result()
        t["frame"] += t1 - t0
        t["score"] += time.perf_counter() - t1
        episode += 1
    env.close()
    return {k: v / n for k, v in t.items()}


def _in_fresh_process(function: str, **settings) -> dict:
    """The JSON object that closed_loop.<function>(**settings) prints last, run in a fresh Python process."""
    import json
    import subprocess
    import sys

    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import closed_loop; "
            f"closed_loop.{function}(**{settings!r})")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def episodes_per_minute(env_name: str, episodes: int, workers: int, policy: str, envs_per_worker: int = 1,
                        checkpoint: str | None = None, max_steps: int | None = None,
                        pool_start_s: float | None = None) -> dict[str, float]:
    """{"episodes_per_minute", "cpu_s_per_episode" / "wall_s_per_episode" (this process's, its loads left out:
    `worker_setup`), "load_cpu_s" (its loads)} of `run_episodes` on ProcessExecutor(workers, pool_start_s) (1: this process; None:
    the default backend's choice, 0: the workers started at once), in a fresh Python process that has imported the
    harness, as `simeval highway` has when it starts them: every count pays what a run pays (loading the
    predictor, the IDM expert of each seed, the workers' start), none reads another's caches."""
    return _in_fresh_process("timed_run", env_name=env_name, episodes=episodes, workers=workers, policy=policy,
                             envs_per_worker=envs_per_worker, checkpoint=checkpoint, max_steps=max_steps,
                             pool_start_s=pool_start_s)


def pool_start_seconds(workers: int) -> float:
    """[s] a map of `workers` trivial items on ProcessExecutor(workers) started at once, in a fresh process that has
    imported the harness: the forkserver's preload, each worker's fork and bind (what POOL_START_S stands for)."""
    return _in_fresh_process("timed_pool_start", workers=workers)["pool_start_s"]


def timed_pool_start(workers: int) -> None:
    """Print {"pool_start_s": ...} (what `pool_start_seconds` runs in a fresh process)."""
    import json

    import simeval.app.episodes  # noqa: F401 -- what `simeval highway` has imported before it starts workers
    from simeval.app.executors import ProcessExecutor

    t0 = time.perf_counter()
    with ProcessExecutor(workers, pool_start_s=0.0) as executor:
        list(executor.map(abs, list(range(workers))))
    print(json.dumps({"pool_start_s": time.perf_counter() - t0}))


def timed_run(env_name: str, episodes: int, workers: int, policy: str, envs_per_worker: int,
              checkpoint: str | None, max_steps: int | None, pool_start_s: float | None = None) -> None:
    """Print {"episodes_per_minute": ...} of one run_episodes (what `episodes_per_minute` runs in a fresh process)."""
    import json

    from simeval.app.episodes import EpisodeSpec
    from simeval.app.executors import ProcessExecutor, setup_seconds
    from simeval.app.request import ModelRequest
    from simeval.app.runs import run_episodes

    specs = [EpisodeSpec(ModelRequest(policy, checkpoint=checkpoint), env=env_name, seed=s, max_steps=max_steps)
             for s in range(episodes)]
    with tempfile.TemporaryDirectory() as tmp:
        t0, cpu0, (load0, load_wall0) = time.perf_counter(), time.process_time(), setup_seconds()
        rows = run_episodes(specs, Path(tmp) / "episodes.jsonl", ProcessExecutor(workers, pool_start_s), progress=False,
                            envs_per_worker=envs_per_worker)
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        load, load_wall = (now - before for now, before in zip(setup_seconds(), (load0, load_wall0)))
    errors = [r for r in rows if r.get("error")]
    if errors:
        raise RuntimeError(f"{len(errors)} benchmark episodes failed, e.g. {errors[0]['error']}")
    print(json.dumps({"episodes_per_minute": episodes / wall * 60.0, "cpu_s_per_episode": (cpu - load) / episodes,
                      "wall_s_per_episode": (wall - load_wall) / episodes, "load_cpu_s": load}))


def main() -> None:
    from scenarios.highway import POLICY_HZ
    from simeval.app.episodes import EpisodeSpec
    from simeval.app.executors import DEFAULT_WORKERS, POOL_START_S, workers_pay_off
    from simeval.app.policy import replan_every

    default_replan_hz = next(f.default for f in dataclasses.fields(EpisodeSpec) if f.name == "replan_hz")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="highway-fast-v0")
    p.add_argument("--steps", type=int, default=300, help="policy steps timed for the per-step costs")
    p.add_argument("--replan-hz", type=float, nargs="+", default=[default_replan_hz],
                   help="simeval highway's --replan-hz: the per-step costs at each, in one run")
    p.add_argument("--episodes", type=int, nargs="*", default=[6],
                   help="episodes per episodes/minute measurement, one measurement per count (none: none)")
    p.add_argument("--workers", type=int, default=DEFAULT_WORKERS,
                   help=f"worker processes beside 1 (default: the default backend's, {DEFAULT_WORKERS} here)")
    p.add_argument("--model", default="cv", help="predictor driven in the episodes/minute runs (and timed per step)")
    p.add_argument("--checkpoint", help="checkpoint folder of --model in the episodes/minute runs")
    p.add_argument("--envs-per-worker", type=int, default=4,
                   help="episodes stepped together in the batched episodes/minute run, 1 worker (1: none)")
    p.add_argument("--max-steps", type=int, help="cap each episode of the episodes/minute runs at this many steps")
    args = p.parse_args()

    for hz in args.replan_hz if args.steps else ():
        every = replan_every(hz, 1.0 / POLICY_HZ)
        c = per_step_costs(args.env, args.steps, args.model, every)
        env_step = c["env_step"]
        plain = c["observe"] + c["frame"] + c["metrics"] + c["scene"] + c["score"]  # a model without raster / prompt
        harness = plain + c["raster"] + c["prompt"]  # a model that uses both
        print(f"{args.env}: per policy step (0.1 s simulated, one substep at {POLICY_HZ} Hz), mean of {args.steps} "
              f"steps, replanning every {every} steps ({hz:g} Hz); [ms]")
        rows = [("highway-env step", env_step), ("observe (history, frame state)", c["observe"]),
                ("light frames (per episode)", c["frame"]),
                ("metrics update", c["metrics"]), ("nuPlan score (per episode)", c["score"]),
                ("Scene at replans", c["scene"]), ("raster at replans", c["raster"]), ("prompt at replans", c["prompt"]),
                (f"{args.model} predict at replans", c["predict"])]
        for label, sec in rows:
            print(f"  {label:30s} {1e3 * sec:8.3f}")
        print(f"  harness / highway-env step, model without raster or prompt: {plain / env_step:.3f}")
        print(f"  harness / highway-env step, model using raster and prompt:  {harness / env_step:.3f}")
        print(f"  raster / highway-env step: {c['raster'] / env_step:.3f}, prompt: {c['prompt'] / env_step:.3f}")
        total = env_step + harness + c["predict"]
        print(f"  {args.model} predict / highway-env step: {c['predict'] / env_step:.3f} "
              f"({100 * c['predict'] / total:.1f} % of the step's wall time)")
    if args.episodes and args.workers > 1:
        start_s = pool_start_seconds(args.workers)
        print(f"  pool start ({args.workers} workers started at once, trivial items): {start_s:.1f} s "
              f"(POOL_START_S {POOL_START_S:g} s)")
    for episodes in args.episodes:
        alone = episodes_per_minute(args.env, episodes, 1, args.model, checkpoint=args.checkpoint,
                                    max_steps=args.max_steps)
        one = alone["episodes_per_minute"]
        print(f"  episodes/minute ({args.model}, {episodes} episodes, 1 process): {one:.1f} "
              f"({alone['cpu_s_per_episode']:.2f} s CPU an episode, the predictor's load {alone['load_cpu_s']:.1f} s)")
        if args.envs_per_worker > 1:
            batched = episodes_per_minute(args.env, episodes, 1, args.model, args.envs_per_worker,
                                          checkpoint=args.checkpoint, max_steps=args.max_steps)["episodes_per_minute"]
            print(f"  episodes/minute ({args.model}, {episodes} episodes, 1 process, {args.envs_per_worker} envs "
                  f"stepped together): {batched:.1f} ({batched / one:.2f} x one at a time)")
        if args.workers <= 1:
            continue
        item_s, item_cpu_s = alone["wall_s_per_episode"], alone["cpu_s_per_episode"]

        def break_even(start: float) -> str:  # the fewest episodes left after the first that start the workers
            left = next((n for n in range(1, 10_000) if workers_pay_off(n, item_cpu_s, item_s, args.workers, start)), None)
            return "never" if left is None else f"{left + 1}"

        print(f"  break-even (simeval.app.executors.workers_pay_off, episodes of {item_s:.2f} s wall, {item_cpu_s:.2f} s "
              f"CPU): the workers pay off from {break_even(start_s + alone['load_cpu_s'])} episodes with the measured "
              f"start and load, {break_even(POOL_START_S + alone['load_cpu_s'])} with POOL_START_S and the load")
        for label, pool_start_s in (("default backend", None), ("workers started at once", 0.0)):
            epm = episodes_per_minute(args.env, episodes, args.workers, args.model, checkpoint=args.checkpoint,
                                      max_steps=args.max_steps, pool_start_s=pool_start_s)["episodes_per_minute"]
            print(f"  episodes/minute ({args.model}, {episodes} episodes, {label}, {args.workers} workers): {epm:.1f} "
                  f"({epm / one:.2f} x 1 process)")


if __name__ == "__main__":
    main()
