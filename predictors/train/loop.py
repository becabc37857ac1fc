"""The training loop: AdamW with a one-cycle schedule over seeded batches, the selection loss after every epoch, the
best epoch kept as the checkpoint and the last state written for `--resume`.

After each epoch the loop writes the last state (weights, AdamW moments, scheduler, RNG) so an interrupted run
continues with `resume=True` and ends exactly where an uninterrupted one would: batches are shuffled with a generator
seeded by (seed, epoch), MTPLoss's draws too. Under an accelerator (predictors.train.distributed) each process trains
on its share of every global batch and the selection loss is summed over every process's share of the samples.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from predictors.decoders import seeded_python_random
from predictors.models import CoverNetModel, read_config, save_checkpoint
from predictors.train.checkpoints import write_json
from predictors.train.distributed import barrier, rng_states, shard, summed
from predictors.train.features import Samples
from predictors.train.profiles import TrainConfig
from simeval.storage import replacing


def _selection_loss(model: CoverNetModel, val: Samples, accelerator: Any | None) -> float:
    """The mean loss over all selection samples: each process evaluates its share, the sums are gathered."""
    if accelerator is None or accelerator.num_processes == 1:
        return evaluate_loss(model, val)
    share = val.take(range(accelerator.process_index, len(val.tokens), accelerator.num_processes))
    total, n = summed(accelerator, [evaluate_loss(model, share) * len(share.tokens), len(share.tokens)])
    return total / max(n, 1)


def _batches(n: int, batch_size: int, generator: torch.Generator | None) -> list[torch.Tensor]:
    order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
    return [order[s:s + batch_size] for s in range(0, n, batch_size)]


def evaluate_loss(model: CoverNetModel, samples: Samples, batch_size: int = 256) -> float:
    """Mean loss of the model's decoder over `samples` (eval mode, no gradients; MTPLoss's random draws seeded)."""
    model.eval()
    total, n = 0.0, 0
    with torch.inference_mode(), seeded_python_random(0):
        for idx in _batches(len(samples.tokens), batch_size, None):
            _, loss = model([samples.features[i] for i in idx], samples.state[idx], samples.future[idx])
            total += float(loss) * len(idx)
            n += len(idx)
    return total / max(n, 1)


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for name, value in st.items():
            tensors[f"{pid}.{name}"] = torch.as_tensor(value).detach().cpu().contiguous()
    return tensors, {"param_groups": sd["param_groups"]}


def _restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def fit(model: CoverNetModel, train: Samples, val: Samples, tcfg: TrainConfig, out: Path, seed: int = 0,
        resume: bool = False, extra: dict[str, Any] | None = None, progress: bool = True, device: str = "cpu",
        accelerator: Any | None = None, selection_split: str = "selection") -> dict[str, Any]:
    """Train, validate each epoch, keep the best checkpoint in `out`; returns the training record.

    `val` is the selection split's samples, `selection_split` its name in the progress lines (train_val, ...).

    With an `accelerator` (`accelerator_for`, predictors.train.distributed) the model trains under DDP and its mixed precision, each process on its
    `shard` of every global batch; the main process alone writes."""
    from tqdm.auto import tqdm

    rank, world = (accelerator.process_index, accelerator.num_processes) if accelerator is not None else (0, 1)
    main = rank == 0
    progress = progress and main
    if world > 1 and device.startswith("cuda"):  # BatchNorm over the global batch, as in one process
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    # steps over global batches, stepped once per global step: the schedule of the single-process run
    steps_per_epoch = math.ceil(len(train.tokens) / tcfg.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tcfg.lr, total_steps=max(1, tcfg.epochs * steps_per_epoch),
                                                pct_start=0.1, anneal_strategy="cos")
    state_path = out / "train_state.json"
    record: dict[str, Any] = {"epochs": tcfg.epochs, "history": [], "best_epoch": None, "best_val_loss": None,
                              "train_seconds": 0.0, "finished": False}
    start = 0
    if resume and state_path.is_file():
        record = json.loads(state_path.read_text())
        weights = load_file(str(out / "last.safetensors"))
        model.load_state_dict(weights, strict=False)
        opt_tensors = load_file(str(out / "last_optimizer.safetensors"))
        _restore_optimizer(opt, {k[4:]: v for k, v in opt_tensors.items() if k.startswith("opt.")}, record["optimizer"])
        sched.load_state_dict(record["scheduler"])
        # a rank the interrupted run did not have (it ran on fewer processes) continues rank 0's stream
        torch.set_rng_state(opt_tensors.get(f"rng.{rank}", opt_tensors["rng"]) if rank else opt_tensors["rng"])
        start = len(record["history"])
    net = model
    if accelerator is not None:  # DDP (and autocast) around the loaded model; the scheduler stays ours, see above
        net, opt = accelerator.prepare(model, opt)
    for epoch in range(start, tcfg.epochs):
        t0 = time.perf_counter()
        model.train()
        gen = torch.Generator().manual_seed(seed * 100003 + epoch)
        batches = _batches(len(train.tokens), tcfg.batch_size, gen)
        # counted by hand: a bar over the batches counts them only when it redraws (every mininterval), so the
        # loss in its postfix would be shown beside a stale count (0/32)
        bar = tqdm(total=len(batches), desc=f"train {model.config.model} epoch {epoch + 1}/{tcfg.epochs}", unit="batch",
                   disable=not progress, leave=False, mininterval=1.0)
        running, seen = 0.0, 0
        with seeded_python_random(seed * 100003 + epoch):  # MTPLoss's draws: a function of (seed, epoch), as the batches
            for idx in batches:
                idx, real, weight = shard(idx, rank, world)
                _, loss = net([train.features[i] for i in idx], train.state[idx], train.future[idx])
                opt.zero_grad(set_to_none=True)
                if accelerator is None:
                    loss.backward()
                else:
                    accelerator.backward(loss * weight)
                opt.step()
                sched.step()
                running += loss.item() * real
                seen += real
                bar.set_postfix(loss=f"{running / max(seen, 1):.3f}", refresh=False)
                bar.update()
        bar.refresh()  # the epoch's last count and loss, whatever the interval
        bar.close()
        if world > 1:
            running, seen = summed(accelerator, [running, seen])
        val_loss = _selection_loss(model, val, accelerator)
        seconds = time.perf_counter() - t0
        record["history"].append({"epoch": epoch + 1, "train_loss": running / max(seen, 1), "val_loss": val_loss, "seconds": seconds})
        record["train_seconds"] += seconds
        improved = record["best_val_loss"] is None or val_loss < record["best_val_loss"]
        if improved:
            record["best_val_loss"], record["best_epoch"] = val_loss, epoch + 1
        if progress:
            print(f"  {model.config.model} epoch {epoch + 1}/{tcfg.epochs}: train loss {running / max(seen, 1):.4f}, "
                  f"{selection_split} loss {val_loss:.4f}{' (best)' if improved else ''}", flush=True)
        rng = rng_states(accelerator)  # every process joins the gather, the main one writes
        if not main:
            continue
        if improved:
            save_checkpoint(out, model, extra={**(extra or {}), "training": _public(record)})
        # the last state, for --resume
        opt_tensors, opt_meta = _optimizer_tensors(opt)
        save_checkpoint(out, model, weights_name="last.safetensors")
        tensors = {f"opt.{k}": v for k, v in opt_tensors.items()}
        tensors.update(rng)
        with replacing(out / "last_optimizer.safetensors") as tmp:
            save_file(tensors, str(tmp))
        record["optimizer"], record["scheduler"] = opt_meta, sched.state_dict()
        write_json(state_path, record)
    record["finished"] = True
    if main:
        write_json(state_path, record)
        # the final record goes into the kept checkpoint's config too
        cfg = read_config(out)
        cfg["training"] = _public(record)
        write_json(out / "config.json", cfg)
    barrier(accelerator)
    return _public(record)


def _public(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in ("optimizer", "scheduler")}
