"""stable-baselines3 PPO steps per second on simeval/Highway-v0 at a small raster (raster_px) vs the paper's 500 px.

Each size: the env alone (zero actions, observation built), then PPO("MultiInputPolicy") learning --steps steps
(rollouts and updates, wall clock), on the CPU with --threads torch threads; obs_keys=("raster", "state").

    python benchmarks/rl.py [--px 64 500] [--steps 256] [--n-steps 128] [--batch-size 32] [--n-epochs 4] [--threads 1]
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def measure(px: int, steps: int, n_steps: int, batch_size: int, n_epochs: int) -> dict[str, float]:
    import gymnasium as gym
    import numpy as np
    from stable_baselines3 import PPO

    import simeval.gym  # noqa: F401  (registers the environments)

    env = gym.make("simeval/Highway-v0", obs_keys=("raster", "state"), raster_px=px)
    env.reset(seed=0)
    zero = np.zeros(2, dtype=np.float32)
    start = time.perf_counter()
    for _ in range(n_steps):
        if any(env.step(zero)[2:4]):
            env.reset()
    env_sps = n_steps / (time.perf_counter() - start)
    model = PPO("MultiInputPolicy", env, n_steps=n_steps, batch_size=batch_size, n_epochs=n_epochs, seed=0,
                device="cpu")
    params = sum(p.numel() for p in model.policy.parameters())
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    ppo_sps = model.num_timesteps / (time.perf_counter() - start)
    env.close()
    return {"raster_px": px, "parameters": params, "env_steps_per_s": env_sps, "ppo_steps_per_s": ppo_sps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--px", type=int, nargs="+", default=[64, 500])
    parser.add_argument("--steps", type=int, default=256)
    parser.add_argument("--n-steps", type=int, default=128)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--n-epochs", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)  # 2 on a loaded 2-core machine: 10-100 x slower convolutions
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    print(f"PPO MultiInputPolicy, n_steps={args.n_steps} batch_size={args.batch_size} n_epochs={args.n_epochs}, "
          f"{args.steps} steps, {args.threads} torch threads, CPU")
    print(f"{'raster_px':>9} {'parameters':>12} {'env steps/s':>12} {'PPO steps/s':>12}")
    for px in args.px:
        r = measure(px, args.steps, args.n_steps, args.batch_size, args.n_epochs)
        print(f"{r['raster_px']:>9} {r['parameters']:>12,} {r['env_steps_per_s']:>12.1f} {r['ppo_steps_per_s']:>12.2f}",
              flush=True)


if __name__ == "__main__":
    main()
