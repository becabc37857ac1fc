"""Processes, devices and precision of a training run: data parallel under `accelerate launch`, mixed precision.

Under `accelerate launch` (more than one process) every process holds all features (each collects them, the local
main process first so the others read its feature cache instead of recomputing), takes every epoch's same seeded
global batches and trains on its share of each (`shard`), weighted so that DDP's gradient average is the gradient
of the global batch's mean loss: the single-process run's maths with the same --batch-size, up to float reduction
order (and dropout masks, which each process draws for its share; BatchNorm statistics are synchronised on CUDA, per
process on CPU, where torch has no SyncBatchNorm). Sums over the processes (`summed`) come back in rank order, so
every rank gets the same bits and picks the same best epoch; only the main process writes files and prints.
`--precision bf16|fp16` runs the forward pass under accelerate's autocast. One process in fp32 runs the plain loop,
without accelerate (`accelerator_for` gives None).
"""
from __future__ import annotations

import contextlib
import os
from typing import Any, Sequence

import torch

from predictors.kinds import PRECISION_NAMES
from simeval.errors import UserError


PRECISIONS = {"fp32": "no", "bf16": "bf16", "fp16": "fp16"}  # --precision -> accelerate's mixed_precision
assert tuple(PRECISIONS) == PRECISION_NAMES, "predictors.kinds.PRECISION_NAMES lists the precisions for the CLI"


# what torchrun (accelerate launch --multi_gpu) and MPI (accelerate launch --cpu --mpirun_hostfile) set, as accelerate reads them
_WORLD_SIZE_VARS = ("WORLD_SIZE", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE")
_RANK_VARS = ("RANK", "PMI_RANK", "OMPI_COMM_WORLD_RANK", "MV2_COMM_WORLD_RANK")


def _first_int_env(names: Sequence[str], default: int) -> int:
    return next((int(os.environ[n]) for n in names if os.environ.get(n)), default)


def launched_world_size() -> int:
    """Processes of the data-parallel run this one is part of (the launcher's environment); 1 for a plain run."""
    return _first_int_env(_WORLD_SIZE_VARS, 1)


def is_main_process() -> bool:
    """True in a plain run and in rank 0 of a launched run (the one that writes and prints)."""
    return _first_int_env(_RANK_VARS, 0) == 0


def _launcher_on_cpu() -> bool:
    return os.environ.get("ACCELERATE_USE_CPU", "false").lower() in ("1", "true", "yes")


def resolve_device(device: str | None, precision: str = "fp32") -> str:
    """The torch device `train` runs on: `device` (default cpu) in a plain run; under `accelerate launch` cpu or
    cuda (default: the launcher's, cuda unless it was started with --cpu or no GPU is here), each process taking
    its own GPU. UserError for a device or precision this machine or launch cannot give."""
    if precision not in PRECISIONS:
        raise UserError(f"--precision {precision}: expected one of {', '.join(PRECISIONS)}")
    cuda = torch.cuda.is_available()
    if launched_world_size() == 1:
        device = device or "cpu"
        if device.startswith("cuda") and not cuda:
            raise UserError(f"--device {device}: no CUDA device is available here (use --device cpu)")
    elif device is None:
        device = "cpu" if _launcher_on_cpu() or not cuda else "cuda"
    elif device not in ("cpu", "cuda"):
        raise UserError(f"--device {device}: under accelerate launch each process takes its own device; pass cpu or cuda")
    elif device == "cuda" and (_launcher_on_cpu() or not cuda):
        raise UserError("--device cuda: accelerate launch runs on CPU here (--cpu or no CUDA device); drop --device "
                        "or launch with --multi_gpu on a machine with GPUs")
    if precision == "fp16" and device == "cpu":
        raise UserError("--precision fp16 needs --device cuda (CPU autocast computes in bf16: use --precision bf16 or fp32)")
    if precision == "bf16" and device.startswith("cuda") and not torch.cuda.is_bf16_supported():
        raise UserError("--precision bf16: this GPU has no bf16 support (use --precision fp16 or fp32)")
    return device


def accelerator_for(device: str, precision: str) -> Any | None:
    """The `accelerate.Accelerator` of a data-parallel or mixed-precision run; None for one process in fp32, whose
    loop stays the plain one. The model is placed by us (`device`, under a launch cuda:<local rank>)."""
    if launched_world_size() == 1 and precision == "fp32":
        return None
    from accelerate import Accelerator

    return Accelerator(cpu=device == "cpu", mixed_precision=PRECISIONS[precision], device_placement=False)


def first_on_local_main(accelerator: Any | None):
    """A context in which the local main process runs before the others (which then read the caches it wrote)."""
    return accelerator.local_main_process_first() if accelerator is not None else contextlib.nullcontext()


def barrier(accelerator: Any | None) -> None:
    if accelerator is not None:
        accelerator.wait_for_everyone()


def shard(idx: torch.Tensor, rank: int, world: int) -> tuple[torch.Tensor, int, float]:
    """This process's share of a global batch: (its indices, how many are real, loss weight).

    The weight len(share) * world / len(batch) turns DDP's average of the processes' mean losses into the global
    batch's mean, also when shares are unequal (the last batch). A process left without a sample (batch smaller
    than the world) runs one at weight 0, since every process must join each gradient all-reduce.
    """
    mine = idx[rank::world]
    if len(mine) == 0:
        return idx[:1], 0, 0.0
    return mine, len(mine), len(mine) * world / len(idx)


def summed(accelerator: Any | None, values: Sequence[float]) -> list[float]:
    """`values` summed over the processes, in rank order, so every process gets the same bits (float64)."""
    if accelerator is None or accelerator.num_processes == 1:
        return list(values)
    mine = torch.tensor(list(values), dtype=torch.float64, device=accelerator.device)
    every = accelerator.gather(mine).view(accelerator.num_processes, len(values)).cpu()  # (world, len(values))
    return [float(v) for v in every.sum(dim=0)]


def rng_states(accelerator: Any | None) -> dict[str, torch.Tensor]:
    """Every process's torch RNG state for the resume file: rng (rank 0, the only one of a plain run), rng.<rank>."""
    state = torch.get_rng_state()
    if accelerator is None or accelerator.num_processes == 1:
        return {"rng": state}
    every = accelerator.gather(state.to(accelerator.device)).view(accelerator.num_processes, -1).cpu()  # (world, L)
    return {("rng" if r == 0 else f"rng.{r}"): every[r].contiguous() for r in range(accelerator.num_processes)}


# --- the loop -------------------------------------------------------------------------------------
