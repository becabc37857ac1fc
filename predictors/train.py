"""Training of the CoverNet image / text / joint predictors: profiles, the loop, checkpoints, resume, the default cache.

Every model kind trains with either decoder (predictors.decoders, `--decoder`): `covernet` over a trajectory set
(`select_trajectory_set`) or `mtp` with M regressed trajectories (`--mtp-modes`) and no set (`decoder_modes`).

`train(...)` fits one model on a training split, computes the loss on a
selection split after every epoch and keeps the best model by that validation
loss (as the paper does) as a checkpoint folder (predictors.models). The
selection split is never the reported one (scenarios.nuscenes.VersionSplits:
train / train_val / val on v1.0-trainval). After each
epoch it also writes the last state (weights, AdamW moments, RNG) so an
interrupted run continues with `resume=True` and ends exactly where an
uninterrupted one would: batches are shuffled with a generator seeded by
(seed, epoch). Scenes come through the `simeval.source.SceneSource` interface;
this package never opens a dataset itself (the shell's `simeval.app.zoo` does, and
trains a missing default checkpoint on first use).

Profiles. `paper` follows the paper: BEiT-B and DistilBERT fully fine-tuned on
the whole training split (GPU), each under its Hugging Face classifier head
(`linear`; `--head covernet` with ResNet-50 gives the CoverNet rows of Table I). `default` is sized for the README's first
command on a 2-core CPU (image + text + joint in at most ~6 minutes): the text
encoder (offline all-MiniLM-L6-v2) is frozen and its CLS embeddings cached;
the image encoder (ImageNet EfficientNet-Lite0 on the raster resized to
`image_size`) keeps its first blocks frozen and cached and fine-tunes the
rest; each model trains on a seeded subset of the training split; joint
trains only its blend layer and head on the cached frozen embeddings. See the
README for the measured time and accuracy cost. `--finetune frozen|full|lora` trains the model's encoder
otherwise than its profile does: frozen (cached embeddings), full, or LoRA adapters through peft on the frozen
weights (`LoraSettings`; like full fine-tuning the encoder then runs at every step, with no feature cache, but
only the adapters and the head train and are stored); the mode and LoRA settings key the default folder. Where
the profile keeps that encoder frozen (the default profile's text models), full and lora are a `FinetuneStage`:
a short second stage that starts from the frozen model's checkpoint.
`architecture` builds the model
a profile would train without weights or data, to count its parameters.

Data parallel. Under `accelerate launch` (more than one process) every process holds all features (each collects them,
the local main process first so the others read its feature cache instead of recomputing), takes every epoch's
same seeded global batches and trains on its share of each (`_shard`), weighted so that DDP's gradient average
is the gradient of the global batch's mean loss: the single-process run's maths with the same --batch-size, up to
float reduction order (and dropout masks, which each process draws for its share; BatchNorm statistics are
synchronised on CUDA, per process on CPU, where torch has no SyncBatchNorm). The selection loss is summed over
every process's share of the selection samples and gathered, so the best epoch is the same on every rank; only
the main process writes files and prints. `--precision bf16|fp16` runs the forward pass under accelerate's
autocast. One process in fp32 runs the plain loop, without accelerate.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from predictors.cache import code_digest
from predictors.covernet import HEADS, HeadConfig
from predictors.decoders import DECODERS, seeded_python_random
from predictors.encoders import (LITE0, ImageEncoderConfig, LoraSettings, TextEncoderConfig, architecture_config,
                                finetune_mode, lora_targets)
from predictors.kinds import KINDS as TRAINABLE
from predictors.kinds import (AGENTS_KINDS, AGENTS_PROMPT_NEIGHBOURS, FINETUNE_MODES, JOINT_TEXT_PART, MTP_MODES,
                              PRECISION_NAMES, PROFILE_NAMES, base_kind, is_joint, uses_image)
from predictors.models import (PROMPT_OF_KIND, CoverNetModel, ModelConfig, damaged, load_model, read_config, save_checkpoint,
                               state_tensor)
from predictors.trajectory_sets import TrajectorySet, select_trajectory_set
from simeval.errors import UserError
from simeval.scene import HISTORY_HZ, Scene
from simeval.source import SceneSource
from simeval.storage import file_sha256_hex, replacing, sha256_hex, write_json_atomic



@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of one model."""

    epochs: int = 10  # passes over the (sub-sampled) training split
    batch_size: int = 64  # samples per step
    lr: float = 1e-3  # AdamW learning rate
    weight_decay: float = 1e-4  # AdamW weight decay
    max_train: int | None = None  # training samples used, a seeded subset (None = the whole split)
    max_val: int | None = None  # selection (validation) samples used, a seeded subset (None = the whole split)


@dataclass(frozen=True)
class FinetuneStage:
    """How `--finetune full|lora` trains a kind whose encoder its profile keeps frozen: as a second stage, from the
    profile's own (frozen-encoder) checkpoint of the kind, whose head it starts with; LoRA's adapters start at
    zero, so that stage starts at the frozen model exactly (linear probing, then fine-tuning: Kumar et al. 2022,
    "Fine-tuning can distort pretrained features"). The frozen stage saw its samples for many epochs on cached
    embeddings; an encoder that runs at every step affords a pass or two on the default profile's CPU budget."""

    train: TrainConfig
    dropout: float | None = 0.0  # TextEncoderConfig.dropout of the trained text encoder: as the frozen one computed


@dataclass(frozen=True)
class Profile:
    """A named set of encoder, head and optimisation settings."""

    name: str
    image: ImageEncoderConfig
    text: TextEncoderConfig
    head: HeadConfig  # its kind is the default of --head
    blend_dim: int  # joint: width of the dense layer blending the frozen embeddings
    train: dict[str, TrainConfig] = field(default_factory=dict)  # per model kind
    finetune: dict[str, FinetuneStage] = field(default_factory=dict)  # per --finetune mode, see FinetuneStage


PROFILES: dict[str, Profile] = {
    # 2-core CPU, ~6 minutes for image + text + joint on the embedded data (see the README for the cost)
    "default": Profile(
        name="default",
        image=ImageEncoderConfig(model="efficientnet-lite0", image_size=128, frozen_blocks=15),
        text=TextEncoderConfig(model="all-MiniLM-L6-v2", max_length=512, frozen=True),
        # covernet: on train_val it beat linear by far for text (the frozen MiniLM's CLS embedding carries little
        # of the prompt's speed, which this head is given as the state) and lost little for image (README,
        # benchmarks/training.py --head)
        head=HeadConfig(kind="covernet", hidden=(512,), dropout=0.1),
        blend_dim=512,
        train={
            "image": TrainConfig(epochs=8, batch_size=64, lr=1e-3, max_train=2000, max_val=500),
            "text": TrainConfig(epochs=30, batch_size=64, lr=1e-3, max_train=2000, max_val=500),
            "text-discrete": TrainConfig(epochs=30, batch_size=64, lr=1e-3, max_train=2000, max_val=500),
            "joint": TrainConfig(epochs=30, batch_size=64, lr=1e-4, max_train=2000, max_val=500),
        },
        # one pass over the frozen model's 2,000 samples (the same seeded subset): ~7 minutes on 2 cores (README);
        # the adapters take a LoRA learning rate, the full encoder one of BERT fine-tuning (its head starts trained)
        finetune={
            "lora": FinetuneStage(TrainConfig(epochs=1, batch_size=16, lr=5e-4, max_train=2000, max_val=500)),
            "full": FinetuneStage(TrainConfig(epochs=1, batch_size=16, lr=5e-5, max_train=2000, max_val=500)),
        },
    ),
    # the paper's encoders, fully fine-tuned on the whole split; meant for a GPU
    "paper": Profile(
        name="paper",
        image=ImageEncoderConfig(model="microsoft/beit-base-patch16-224-pt22k-ft22k", image_size=224, frozen_blocks=0),
        text=TextEncoderConfig(model="distilbert-base-uncased", max_length=512, frozen=False),
        # the Hugging Face classifiers of the paper; with --head covernet the devkit head (4096 hidden)
        head=HeadConfig(kind="linear", hidden=(4096,), dropout=0.0),
        blend_dim=4096,  # the joint classifier: concatenated embeddings -> 4096 -> K
        train={
            "image": TrainConfig(epochs=20, batch_size=16, lr=2e-5),
            "text": TrainConfig(epochs=20, batch_size=16, lr=2e-5),
            "text-discrete": TrainConfig(epochs=20, batch_size=16, lr=2e-5),
            "joint": TrainConfig(epochs=20, batch_size=64, lr=1e-3),
        },
    ),
}


assert tuple(PROFILES) == PROFILE_NAMES, "predictors.kinds.PROFILE_NAMES lists the profiles for the CLI"


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise UserError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return PROFILES[name]


def head_of(profile: Profile, head: str | None) -> HeadConfig:
    """The profile's head, of kind `head` when one is given (--head)."""
    if head is None:
        return profile.head
    if head not in HEADS:
        raise UserError(f"unknown head {head!r}; known: {', '.join(HEADS)}")
    return replace(profile.head, kind=head)


@dataclass(frozen=True)
class DecoderModes:
    """What a decoder predicts over: the trajectory set (covernet) or none (mtp), and how many modes."""

    decoder: str  # predictors.decoders.DECODERS
    trajectory_set: TrajectorySet | None  # covernet: the set the head classifies over; mtp: None
    num_modes: int  # K: the set's size, or MTP's M

    @property
    def key(self) -> str:
        """The part of the default checkpoint folder's name that tells the outputs apart: the set's hash, mtp<M>."""
        return self.trajectory_set.sha if self.trajectory_set is not None else f"{self.decoder}{self.num_modes}"


def decoder_modes(train_source: SceneSource | None, decoder: str | None = None, mtp_modes: int | None = None,
                  modes: int | None = None, epsilon: float | None = None,
                  trajectory_set: str | Path | None = None) -> DecoderModes:
    """The decoder's outputs: for covernet (default) the set `select_trajectory_set` gives for `modes` /
    `epsilon` / `trajectory_set`; for mtp `mtp_modes` trajectories (default MTP_MODES) and no set.
    UserError for a set option beside mtp, or `mtp_modes` beside covernet."""
    decoder = decoder or "covernet"
    if decoder not in DECODERS:
        raise UserError(f"unknown decoder {decoder!r}; known: {', '.join(DECODERS)}")
    if decoder == "covernet":
        if mtp_modes is not None:
            raise UserError(f"--mtp-modes {mtp_modes}: needs --decoder mtp (the covernet decoder's modes are its trajectory set)")
        tset = select_trajectory_set(train_source, modes, epsilon, trajectory_set)
        return DecoderModes(decoder, tset, len(tset))
    given = [name for name, v in (("--modes", modes), ("--epsilon", epsilon), ("--trajectory-set", trajectory_set))
             if v is not None]
    if given:
        raise UserError(f"{' and '.join(given)}: the mtp decoder regresses its trajectories and has no trajectory set "
                        "(its number of modes is --mtp-modes)")
    num_modes = MTP_MODES if mtp_modes is None else mtp_modes
    if num_modes < 1:
        raise UserError(f"--mtp-modes {num_modes}: must be at least 1")
    return DecoderModes(decoder, None, num_modes)


# --- data -----------------------------------------------------------------------------------------

_SCENES: dict[tuple[str, str], Scene] = {}


def _scenes(source, tokens: Sequence[str]) -> list[Scene]:
    out = []
    for t in tokens:
        key = (source.fingerprint, t)
        if key not in _SCENES:
            _SCENES[key] = source.scene(t)
        out.append(_SCENES[key])
    return out


def subset(tokens: Sequence[str], n: int | None, seed: int) -> list[str]:
    """A seeded subset of n tokens (all when n is None or large enough), in a fixed order.

    The same permutation serves every model, so smaller subsets are prefixes of larger ones
    and the joint model's samples are ones its image and text parts were trained on.
    """
    tokens = sorted(tokens)
    if n is None or n >= len(tokens):
        return tokens
    perm = np.random.default_rng(seed).permutation(len(tokens))
    return [tokens[i] for i in perm[:n]]


@dataclass
class Samples:
    """Stage-1 features, agent states (N, 3) and futures (N, 12, 2) [m] of a split, in token order."""

    tokens: list[str]
    features: list[torch.Tensor]
    state: torch.Tensor
    future: torch.Tensor


@dataclass(frozen=True)
class ChunkFeatures:
    """Scenes and frozen-part features of a chunk of tokens: what `collect` maps over the chunks (picklable, so a
    worker process or a Ray actor can run it; the source reopens there from its dataroot)."""

    model: CoverNetModel
    source: Any

    def __call__(self, tokens: Sequence[str]) -> tuple[list[str], list[torch.Tensor], torch.Tensor | None, torch.Tensor | None]:
        """(kept tokens, their features, states (N, 3), futures (N, 12, 2) [m]) of the tokens with a full future."""
        scenes = [sc for sc in _scenes(self.source, tokens) if sc.future_xy is not None]
        if not scenes:
            return [], [], None, None
        futures = torch.from_numpy(np.stack([sc.future_xy for sc in scenes]).astype(np.float32))  # (N, 12, 2)
        return [sc.token for sc in scenes], list(self.model.frozen_features(scenes)), state_tensor(scenes), futures


MapChunks = Callable[[Callable[[Sequence[str]], Any], list[Sequence[str]]], Iterable[Any]]


def collect(model: CoverNetModel, source, tokens: Sequence[str], desc: str, progress: bool = True, chunk: int = 128,
            map_chunks: MapChunks | None = None) -> Samples:
    """Build scenes and frozen-part features (cached when frozen) for `tokens`, with a progress bar.

    map_chunks(fn, chunks): fn of each chunk of `chunk` tokens, yielded in chunk order (default: the built-in
    `map`, in this process); the shell hands in its executors' so the chunks run in worker processes or on Ray.
    """
    from tqdm.auto import tqdm

    feats: list[torch.Tensor] = []
    states, futures, kept = [], [], []
    chunks = [tokens[s:s + chunk] for s in range(0, len(tokens), chunk)]
    bar = tqdm(total=len(tokens), desc=desc, unit="sample", disable=not progress, leave=False)
    for part, (kept_tokens, part_feats, part_states, part_futures) in zip(chunks, (map_chunks or map)(ChunkFeatures(model, source), chunks)):
        if kept_tokens:
            feats.extend(part_feats)
            states.append(part_states)
            futures.append(part_futures)
            kept.extend(kept_tokens)
        bar.update(len(part))
    bar.close()
    if not kept:
        raise UserError(f"{desc}: no sample with a full 6 s future")
    return Samples(kept, feats, torch.cat(states), torch.cat(futures))


# --- processes and precision ---------------------------------------------------------------------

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


def _accelerator(device: str, precision: str) -> Any | None:
    """The `accelerate.Accelerator` of a data-parallel or mixed-precision run; None for one process in fp32, whose
    loop stays the plain one. The model is placed by us (`device`, under a launch cuda:<local rank>)."""
    if launched_world_size() == 1 and precision == "fp32":
        return None
    from accelerate import Accelerator

    return Accelerator(cpu=device == "cpu", mixed_precision=PRECISIONS[precision], device_placement=False)


def _first_on_local_main(accelerator: Any | None):
    """A context in which the local main process runs before the others (which then read the caches it wrote)."""
    return accelerator.local_main_process_first() if accelerator is not None else contextlib.nullcontext()


def _barrier(accelerator: Any | None) -> None:
    if accelerator is not None:
        accelerator.wait_for_everyone()


def _shard(idx: torch.Tensor, rank: int, world: int) -> tuple[torch.Tensor, int, float]:
    """This process's share of a global batch: (its indices, how many are real, loss weight).

    The weight len(share) * world / len(batch) turns DDP's average of the processes' mean losses into the global
    batch's mean, also when shares are unequal (the last batch). A process left without a sample (batch smaller
    than the world) runs one at weight 0, since every process must join each gradient all-reduce.
    """
    mine = idx[rank::world]
    if len(mine) == 0:
        return idx[:1], 0, 0.0
    return mine, len(mine), len(mine) * world / len(idx)


def _part(samples: Samples, idx: Sequence[int]) -> Samples:
    idx = list(idx)
    return Samples([samples.tokens[i] for i in idx], [samples.features[i] for i in idx], samples.state[idx],
                   samples.future[idx])


def _summed(accelerator: Any | None, values: Sequence[float]) -> list[float]:
    """`values` summed over the processes, in rank order, so every process gets the same bits (float64)."""
    if accelerator is None or accelerator.num_processes == 1:
        return list(values)
    mine = torch.tensor(list(values), dtype=torch.float64, device=accelerator.device)
    every = accelerator.gather(mine).view(accelerator.num_processes, len(values)).cpu()  # (world, len(values))
    return [float(v) for v in every.sum(dim=0)]


def _selection_loss(model: CoverNetModel, val: Samples, accelerator: Any | None) -> float:
    """The mean loss over all selection samples: each process evaluates its share, the sums are gathered."""
    if accelerator is None or accelerator.num_processes == 1:
        return evaluate_loss(model, val)
    share = _part(val, range(accelerator.process_index, len(val.tokens), accelerator.num_processes))
    total, n = _summed(accelerator, [evaluate_loss(model, share) * len(share.tokens), len(share.tokens)])
    return total / max(n, 1)


def _rng_states(accelerator: Any | None) -> dict[str, torch.Tensor]:
    """Every process's torch RNG state for the resume file: rng (rank 0, the only one of a plain run), rng.<rank>."""
    state = torch.get_rng_state()
    if accelerator is None or accelerator.num_processes == 1:
        return {"rng": state}
    every = accelerator.gather(state.to(accelerator.device)).view(accelerator.num_processes, -1).cpu()  # (world, L)
    return {("rng" if r == 0 else f"rng.{r}"): every[r].contiguous() for r in range(accelerator.num_processes)}


# --- the loop -------------------------------------------------------------------------------------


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
        accelerator: Any | None = None) -> dict[str, Any]:
    """Train, validate each epoch, keep the best checkpoint in `out`; returns the training record.

    With an `accelerator` (`_accelerator`) the model trains under DDP and its mixed precision, each process on its
    `_shard` of every global batch; the main process alone writes."""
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
        bar = tqdm(batches, desc=f"train {model.config.model} epoch {epoch + 1}/{tcfg.epochs}", unit="batch",
                   disable=not progress, leave=False, mininterval=1.0)
        running, seen = 0.0, 0
        with seeded_python_random(seed * 100003 + epoch):  # MTPLoss's draws: a function of (seed, epoch), as the batches
            for idx in bar:
                idx, real, weight = _shard(idx, rank, world)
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
                bar.set_postfix(loss=f"{running / max(seen, 1):.3f}")
        bar.close()
        if world > 1:
            running, seen = _summed(accelerator, [running, seen])
        val_loss = _selection_loss(model, val, accelerator)
        seconds = time.perf_counter() - t0
        record["history"].append({"epoch": epoch + 1, "train_loss": running / max(seen, 1), "val_loss": val_loss, "seconds": seconds})
        record["train_seconds"] += seconds
        improved = record["best_val_loss"] is None or val_loss < record["best_val_loss"]
        if improved:
            record["best_val_loss"], record["best_epoch"] = val_loss, epoch + 1
        if progress:
            print(f"  {model.config.model} epoch {epoch + 1}/{tcfg.epochs}: train loss {running / max(seen, 1):.4f}, "
                  f"val loss {val_loss:.4f}{' (best)' if improved else ''}", flush=True)
        rng = _rng_states(accelerator)  # every process joins the gather, the main one writes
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
        _write_json(state_path, record)
    record["finished"] = True
    if main:
        _write_json(state_path, record)
        # the final record goes into the kept checkpoint's config too
        cfg = read_config(out)
        cfg["training"] = _public(record)
        _write_json(out / "config.json", cfg)
    _barrier(accelerator)
    return _public(record)


def future_speed_range_mps(futures: np.ndarray) -> list[float]:
    """[1st, 99th] percentile [m/s] of the step speeds of (N, 12, 2) agent-frame futures (from the origin at 2 Hz):
    the speeds a model has seen; closed loop reports the share of steps outside them (ood_speed_share)."""
    paths = np.concatenate([np.zeros((len(futures), 1, 2)), np.asarray(futures, dtype=np.float64)], axis=1)
    speeds = np.linalg.norm(np.diff(paths, axis=1), axis=2).ravel() * HISTORY_HZ
    return [round(float(v), 3) for v in np.percentile(speeds, [1, 99])]


def _public(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in ("optimizer", "scheduler")}


def _write_json(path: Path, obj: Any) -> None:
    write_json_atomic(path, obj, indent=2, sort_keys=True, default=str)


# --- putting it together --------------------------------------------------------------------------


def finetune_stage(kind: str, profile: Profile, finetune: str | None) -> FinetuneStage | None:
    """The profile's FinetuneStage when `finetune` trains an encoder the profile keeps frozen for `kind`, else None
    (then the kind trains as the profile's `train` says, from scratch)."""
    stage = profile.finetune.get(finetune) if finetune is not None else None
    if stage is None or is_joint(kind):
        return None
    encoder = profile.image if kind == "image" else profile.text
    return stage if finetune_mode(encoder) == "frozen" else None


def check_finetune(kind: str, finetune: str | None, lora: LoraSettings | None) -> None:
    """UserError for fine-tuning options no `kind` model takes (before any data or weights are read)."""
    if finetune is None:
        if lora is not None:
            raise UserError("--lora-rank, --lora-alpha and --lora-targets need --finetune lora")
        return
    if finetune not in FINETUNE_MODES:
        raise UserError(f"--finetune {finetune}: expected one of {', '.join(FINETUNE_MODES)}")
    if is_joint(kind):
        raise UserError(f"--finetune: {kind} trains its blend layer and head on its frozen, already trained parts; "
                        "train its image and text parts with --finetune instead")
    if finetune != "lora" and lora is not None:
        raise UserError(f"--lora-rank, --lora-alpha and --lora-targets need --finetune lora, not {finetune}")


def _finetuned(kind: str, profile: Profile, image: ImageEncoderConfig, text: TextEncoderConfig, finetune: str | None,
               lora: LoraSettings | None) -> tuple[ImageEncoderConfig, TextEncoderConfig]:
    """The encoder configs with the encoder of `kind` trained as `finetune` says (None: as the profile has it);
    LoRA's targets are resolved for the encoder's architecture, so the checkpoint names them."""
    check_finetune(kind, finetune, lora)
    if finetune is None:
        return image, text
    encoder = image if kind == "image" else text
    if finetune == "lora":
        if encoder.model == LITE0:
            raise UserError(f"--finetune lora: {LITE0} has no attention projections to adapt; use a transformers image "
                            "encoder (--image-encoder microsoft/beit-base-patch16-224-pt22k-ft22k) or --finetune full")
        lora = lora or LoraSettings()
        lora = replace(lora, targets=lora_targets(lora, architecture_config(encoder.model)))
    else:
        lora = None
    if kind == "image":
        return replace(image, frozen_blocks={"frozen": -1}.get(finetune, 0), lora=lora), text
    stage = finetune_stage(kind, profile, finetune)
    return image, replace(text, frozen=finetune == "frozen", lora=lora,
                          dropout=stage.dropout if stage is not None else text.dropout)


def _model_config(kind: str, profile: Profile, head: HeadConfig, num_modes: int, trajectory_set_sha: str,
                  epsilon_m: float | None, fingerprint: str, image_model: str | None, text_model: str | None,
                  decoder: str = "covernet", finetune: str | None = None, lora: LoraSettings | None = None) -> ModelConfig:
    image = replace(profile.image, model=image_model) if image_model else profile.image
    if image_model and image_model != "efficientnet-lite0" and image.frozen_blocks > 0:
        image = replace(image, frozen_blocks=-1)  # transformers image models freeze all or nothing
    text = replace(profile.text, model=text_model) if text_model else profile.text
    text = replace(text, prompt=PROMPT_OF_KIND.get(kind, "bezier"))
    image, text = _finetuned(kind, profile, image, text, finetune, lora)
    return ModelConfig(model=kind, num_modes=num_modes, trajectory_set_sha=trajectory_set_sha, epsilon_m=epsilon_m,
                       image=image if uses_image(kind) else None,
                       text=text if kind != "image" else None,
                       head=head, blend_dim=profile.blend_dim if is_joint(kind) else 0,
                       profile=profile.name, data_fingerprint=fingerprint, decoder=decoder)


def default_folder(kind: str, profile: str, tset_sha: str, fingerprint: str, overrides: dict[str, Any] | None = None) -> Path:
    """cache_dir()/checkpoints/<model>-<profile><settings hash>-<set hash>-<data fingerprint>[-<overrides hash>].

    `tset_sha` is `DecoderModes.key`: the set's hash for the covernet decoder, mtp<M> for mtp, so the two coexist.

    The settings hash covers the profile settings that shape this model (`_settings_digest`), so changing them
    never reuses an old checkpoint, and changing another model's settings does not retrain this one.
    """
    from simeval.paths import cache_dir

    settings = _settings_digest(kind, get_profile(profile))
    name = f"{kind}-{profile}{settings}-{tset_sha}-{sha256_hex(str(fingerprint), length=12)}"
    if overrides:
        name += "-" + sha256_hex(json.dumps(overrides, sort_keys=True), length=8)
    return cache_dir() / "checkpoints" / name


def _settings_digest(kind: str, profile: Profile) -> str:
    """Hash of the profile settings that shape a `kind` model (joint: its parts' too), 6 hex digits."""
    base = base_kind(kind)  # a *-agents kind trains like the kind it extends; its name keeps its folders apart
    parts = ("image", "text", "joint") if base == "joint" else (base,)
    # a covernet head hashes as before heads had kinds, so the checkpoints trained then keep their folders
    head = {k: v for k, v in asdict(profile.head).items() if (k, v) != ("kind", "covernet")}
    relevant = {"head": head, "train": {p: asdict(profile.train[p]) for p in parts if p in profile.train}}
    if uses_image(kind):
        relevant["image"] = _encoder_settings(profile.image)
    if kind != "image":
        relevant["text"] = _encoder_settings(profile.text)
    if is_joint(kind):
        relevant["blend_dim"] = profile.blend_dim
    if kind in AGENTS_KINDS:
        relevant["neighbours"] = AGENTS_PROMPT_NEIGHBOURS
    # the code that turns Scenes into the model's inputs: a changed prompt or raster must not reuse a model
    # trained on the old one
    relevant["inputs"] = [code_digest(m) for m in _INPUT_MODULES[base]]
    return sha256_hex(json.dumps(relevant, sort_keys=True, default=str), length=6)


def _encoder_settings(encoder: ImageEncoderConfig | TextEncoderConfig) -> dict[str, Any]:
    """An encoder config as its settings hash sees it: without LoRA (and a text encoder's own dropout) it hashes as
    before those settings were, so the checkpoints trained then keep their folders."""
    out = asdict(encoder)
    for name in ("lora", "dropout"):
        if name in out and out[name] is None:
            del out[name]
    return out


# the code that makes each kind's inputs (the prompts' Bézier fit is simeval.geometry's): a change retrains
_RASTER, _PROMPTS = ("simeval.representations.raster",), ("simeval.representations.prompts", "simeval.geometry")
_INPUT_MODULES = {"image": _RASTER, "text": _PROMPTS, "text-discrete": _PROMPTS, "joint": _RASTER + _PROMPTS}


def is_finished(folder: Path) -> bool:
    """True when `folder` holds a finished training run (its best checkpoint and a finished train_state.json)."""
    state = folder / "train_state.json"
    return (folder / "config.json").is_file() and state.is_file() and json.loads(state.read_text()).get("finished", False)


def data_fingerprint(train_source: SceneSource, selection_source: SceneSource) -> str:
    """The identity of the data a checkpoint is made from: its training and its selection split."""
    return sha256_hex(train_source.fingerprint, selection_source.fingerprint, length=16)


def train(model: str, train_source: SceneSource, selection_source: SceneSource, profile: str = "default",
          modes: int | None = None, epsilon: float | None = None, epochs: int | None = None,
          batch_size: int | None = None, device: str | None = None, out: str | Path | None = None, resume: bool = False,
          seed: int = 0, image_model: str | None = None, text_model: str | None = None, max_train: int | None = None,
          max_val: int | None = None, trajectory_set: str | Path | None = None, head: str | None = None,
          parts: dict[str, Path] | None = None, progress: bool = True, precision: str = "fp32",
          decoder: str | None = None, mtp_modes: int | None = None, map_chunks: MapChunks | None = None,
          finetune: str | None = None, lora: LoraSettings | None = None) -> Path:
    """Train `model` on `train_source`, keep the epoch of least loss on `selection_source`; returns the checkpoint
    folder (that epoch).

    The sources are any `simeval.source.SceneSource` (tokens, scene(token), fingerprint), with disjoint scenes;
    the split results are reported on must be a third one.
    The trajectory set is `predictors.trajectory_sets.select_trajectory_set`: an official nuScenes pickle given as
    `trajectory_set` (read with the restricted unpickler); for --modes (default 64) the official file in the cache
    folder when it is there; else the greedy cover of the training futures for --modes / --epsilon.
    `head` ("linear" or "covernet", predictors.covernet.HEADS) replaces the profile's kind of head.
    `decoder` "mtp" (predictors.decoders) trains `mtp_modes` regressed trajectories instead, with no set
    (`decoder_modes`).
    `finetune` ("frozen", "full", "lora": predictors.kinds.FINETUNE_MODES) trains the encoder so instead of as the
    profile has it; "lora" with `lora`'s rank, alpha and targets (default LoraSettings()). Where the profile keeps
    the encoder frozen and has a FinetuneStage for the mode, training follows the stage's TrainConfig and starts
    from the kind's frozen default checkpoint (trained first, into the cache, when missing), recorded in the
    config's `parts["start"]`.
    `joint` needs `parts`: the checkpoint folders of its trained image and text models (same data, set and
    profile), whose encoders it freezes. Without `out` the checkpoint goes to the default cache folder
    (`default_folder`). `map_chunks` runs the frozen-feature extraction (`collect`).
    `device` and `precision` ("fp32", "bf16", "fp16") are `resolve_device`'s; under `accelerate launch` every
    process calls this and they train one model data-parallel (see the module docstring), which its config.json
    records as `world_size`.
    """
    if model not in TRAINABLE:
        raise UserError(f"cannot train {model!r}; trainable models: {', '.join(TRAINABLE)}")
    prof = get_profile(profile)
    head_cfg = head_of(prof, head)
    device = resolve_device(device, precision)
    stage = finetune_stage(model, prof, finetune)
    tcfg = stage.train if stage is not None else prof.train[base_kind(model)]
    # settings given as they are anyway do not key another folder (--max-train 2000 on the default profile)
    overrides = {k: v for k, v in dict(epochs=epochs, batch_size=batch_size, max_train=max_train, max_val=max_val).items()
                 if v is not None and v != getattr(tcfg, k)}
    tcfg = replace(tcfg, **overrides)
    if tcfg.epochs < 1 or tcfg.batch_size < 1:
        raise UserError(f"--epochs and --batch-size must be positive, got {tcfg.epochs} and {tcfg.batch_size}")
    if is_joint(model) and not parts:
        raise UserError(f"training {model} needs the checkpoint folders of its trained image and "
                        f"{JOINT_TEXT_PART[model]} parts")
    accelerator = _accelerator(device, precision)
    if accelerator is not None and device == "cuda":
        device = str(accelerator.device)  # cuda:<local rank>
    world, main = launched_world_size(), is_main_process()
    progress = progress and main
    torch.manual_seed(seed)
    train_src, selection_src = train_source, selection_source
    with _first_on_local_main(accelerator):  # a greedy cover is built once and cached
        outputs = decoder_modes(train_src, decoder, mtp_modes, modes, epsilon, trajectory_set)
    tset = outputs.trajectory_set
    fingerprint = data_fingerprint(train_src, selection_src)
    cfg = _model_config(model, prof, head_cfg, outputs.num_modes, tset.sha if tset is not None else "",
                        tset.epsilon_m if tset is not None else None,
                        fingerprint, image_model, text_model, outputs.decoder, finetune, lora)
    key = folder_overrides(prof, seed=seed, image_model=image_model, text_model=text_model, head=head,
                           precision=precision, finetune=finetune, lora=lora, **overrides)
    folder = Path(out) if out is not None else default_folder(model, profile, outputs.key, fingerprint, key)
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / "train_state.json").is_file():
        state = json.loads((folder / "train_state.json").read_text())
        if state.get("finished") and (folder / "config.json").is_file() and (resume or out is None):
            _check_same(folder, cfg, tcfg)
            return folder
        if not resume and out is not None:
            raise UserError(f"{folder} already holds a training run; pass --resume to continue it or choose another --out")
        _check_same(folder, cfg, tcfg)
        resume = True
    elif resume and out is not None:
        raise UserError(f"--resume: {folder} holds no interrupted training run (no train_state.json)")
    _barrier(accelerator)  # every process has read the folder's state before the main one writes there

    t_start = time.perf_counter()
    start_from = None
    if stage is not None:  # the frozen-encoder checkpoint this stage starts from, trained first when missing
        start_from = train(model, train_source, selection_source, profile=profile, modes=modes, epsilon=epsilon,
                           device=device, seed=seed, image_model=image_model, text_model=text_model,
                           trajectory_set=trajectory_set, head=head, progress=progress, precision=precision,
                           decoder=decoder, mtp_modes=mtp_modes, map_chunks=map_chunks)
        cfg = replace(cfg, parts={"start": f"{start_from.name}@{_weights_digest(start_from)}"})
    if is_joint(model):
        mdl, cfg = _joint_model(cfg, tset, parts)
    else:
        mdl = CoverNetModel(cfg, tset.trajectories if tset is not None else None)
    if start_from is not None:
        _start_from(mdl, start_from)
    mdl.to(device)
    n_total = len(train_src.tokens)
    tr_tokens = subset(train_src.tokens, tcfg.max_train, seed)
    va_tokens = subset(selection_src.tokens, tcfg.max_val, seed)
    if progress:
        print(f"simeval train: {model} ({profile} profile) on {len(tr_tokens)} of {n_total} training samples "
              f"({train_src.split}), {len(va_tokens)} selection samples ({selection_src.split}), "
              f"{f'{len(tset)} trajectories ({tset.source})' if tset is not None else f'mtp decoder, {outputs.num_modes} modes'} "
              f"-> {folder}", flush=True)
    if main:
        _write_json(folder / "train_request.json", {"model": cfg.to_json(), "train": asdict(tcfg), "seed": seed})
    t0 = time.perf_counter()
    # every process needs all features (its share of each epoch's batches changes); the local main one computes
    # them first, the others then read them from the feature cache (and compute only what is not cacheable)
    with _first_on_local_main(accelerator):
        tr = collect(mdl, train_src, tr_tokens, f"{model}: features of the training samples", progress,
                     map_chunks=map_chunks)
        va = collect(mdl, selection_src, va_tokens, f"{model}: features of the selection samples", progress,
                     map_chunks=map_chunks)
    feature_seconds = time.perf_counter() - t0
    extra = {"data": {"train_samples": len(tr.tokens), "val_samples": len(va.tokens), "train_split_size": n_total,
                      "dataroot": str(getattr(train_src, "dataroot", "")), "version": getattr(train_src, "version", None),
                      "train_split": train_src.split, "selection_split": selection_src.split,
                      "future_speed_mps_p1_p99": future_speed_range_mps(tr.future.numpy())},
             "train_config": asdict(tcfg), "seed": seed,
             "trajectory_set": None if tset is None else {"sha": tset.sha, "size": len(tset), "epsilon_m": tset.epsilon_m,
                                         "source": tset.source, "label": tset.label},
             "world_size": world, "precision": precision}
    record = fit(mdl, tr, va, tcfg, folder, seed=seed, resume=resume, extra=extra, progress=progress, device=device,
                 accelerator=accelerator)
    total = time.perf_counter() - t_start
    if main:
        cfg_json = read_config(folder)
        cfg_json["training"].update({"feature_seconds": feature_seconds, "total_seconds": total})
        _write_json(folder / "config.json", cfg_json)
    _barrier(accelerator)  # the checkpoint is complete for every process (joint loads its parts next)
    if progress:
        print(f"simeval train: {model} done in {total:.0f} s (features {feature_seconds:.0f} s); best val loss "
              f"{record['best_val_loss']:.4f} at epoch {record['best_epoch']}; checkpoint {folder}", flush=True)
    return folder


def _check_same(folder: Path, cfg: ModelConfig, tcfg: TrainConfig) -> None:
    """A run found in `folder` must have been started with the same model, set, prompt and encoders."""
    path = folder / "train_request.json"
    if not path.is_file():
        return
    old = json.loads(path.read_text())
    prev = ModelConfig.from_json(old["model"])
    checks = [("model", prev.model, cfg.model), ("trajectory set", prev.trajectory_set_sha, cfg.trajectory_set_sha),
              ("prompt type", prev.prompt, cfg.prompt),
              ("image encoder", prev.image and prev.image.model, cfg.image and cfg.image.model),
              ("text encoder", prev.text and prev.text.model, cfg.text and cfg.text.model),
              ("head", prev.head.kind, cfg.head.kind), ("decoder", prev.decoder, cfg.decoder),
              ("image fine-tuning", prev.image and prev.image.lora, cfg.image and cfg.image.lora),
              ("text fine-tuning", prev.text and (finetune_mode(prev.text), prev.text.lora),
               cfg.text and (finetune_mode(cfg.text), cfg.text.lora)),
              ("number of modes", prev.num_modes, cfg.num_modes),
              ("data", prev.data_fingerprint, cfg.data_fingerprint), ("profile", prev.profile, cfg.profile)]
    for what, a, b in checks:
        if a != b:
            raise UserError(f"{folder}: the run there was started for {what} {a!r}, not {b!r}; choose another --out")
    if old.get("train") != asdict(tcfg):
        raise UserError(f"{folder}: the run there used training settings {old.get('train')}, not {asdict(tcfg)}; "
                        "resume with the same settings or choose another --out")


def _joint_model(cfg: ModelConfig, tset: TrajectorySet | None, parts: dict[str, Path]) -> tuple[CoverNetModel, ModelConfig]:
    """The joint model built on its trained image and text parts (checkpoint folders, the same decoder and
    modes), encoders frozen."""
    same = {"trajectory_set": tset} if tset is not None else {"mtp_modes": cfg.num_modes}
    part_kinds = {"image": "image", "text": JOINT_TEXT_PART[cfg.model]}
    part_models = {part: load_model(parts[part], device="cpu", model=kind, decoder=cfg.decoder, **same)[0]
                   for part, kind in part_kinds.items()}
    cfg = replace(cfg, image=part_models["image"].config.image, text=part_models["text"].config.text,
                  parts={p: f"{Path(f).name}@{_weights_digest(f)}" for p, f in parts.items()})
    model = CoverNetModel(cfg, tset.trajectories if tset is not None else None)
    model.image.load_state_dict(part_models["image"].image.state_dict())
    model.text.load_state_dict(part_models["text"].text.state_dict())
    model.image.requires_grad_(False)
    model.text.requires_grad_(False)
    return model, cfg


def _start_from(model: CoverNetModel, folder: Path) -> None:
    """Load a FinetuneStage's starting checkpoint into `model`: every weight but the encoders' (the pre-trained ones
    they both start from; LoRA's adapters start at zero, so `model` then computes what that checkpoint does)."""
    start, _ = load_model(folder, device="cpu", model=model.config.model, decoder=model.config.decoder)
    weights = {k: v for k, v in start.state_dict().items() if not k.startswith(("text.", "image."))}
    missing, unexpected = model.load_state_dict(weights, strict=False)
    stray = [k for k in missing if not k.startswith(("text.", "image."))] + list(unexpected)
    if stray:
        raise damaged(folder, f"its weights do not fit this model ({', '.join(stray[:3])})")


def _weights_digest(folder: Path) -> str:
    return file_sha256_hex(Path(folder) / "model.safetensors")


def folder_overrides(profile: Profile, seed: int = 0, image_model: str | None = None, text_model: str | None = None,
                     head: str | None = None, precision: str = "fp32", finetune: str | None = None,
                     lora: LoraSettings | None = None, **settings: Any) -> dict[str, Any]:
    """The settings that differ from the profile's defaults: they become part of the default folder's name.

    Mixed precision trains another model, the number of processes does not (the same global batches). A
    --finetune mode is named whenever it is given (the profile's mode differs between image and text models),
    LoRA with its rank, alpha and targets as given."""
    out = {k: v for k, v in settings.items() if v is not None}
    if finetune is not None:
        out["finetune"] = finetune
        if finetune in profile.finetune:  # its stage's settings (used where the kind's encoder is frozen)
            out["finetune_stage"] = asdict(profile.finetune[finetune])
    if lora is not None:
        out["lora"] = asdict(lora)
    if precision != "fp32":
        out["precision"] = precision
    if seed:
        out["seed"] = seed
    if image_model and image_model != profile.image.model:
        out["image_model"] = image_model
    if text_model and text_model != profile.text.model:
        out["text_model"] = text_model
    if head and head != profile.head.kind:
        out["head"] = head
    return out


def architecture(model: str, num_modes: int, profile: str = "default", head: str | None = None,
                 image_model: str | None = None, text_model: str | None = None, decoder: str = "covernet",
                 finetune: str | None = None, lora: LoraSettings | None = None) -> dict[str, Any]:
    """What `train` would build for `model`, built from the encoders' published configurations on the meta device
    (no weights, no data, no hub, nothing allocated) with the head sized for `num_modes` modes of `decoder`: the
    model's settings and its parameter counts (CoverNetModel.parameter_counts). A joint model's encoders are the
    profile's, frozen, as its trained parts would give them. With `finetune` "lora" peft adds the adapters on the
    meta device too, so "trainable" counts them and the head (nothing else requires gradients)."""
    if model not in TRAINABLE:
        raise UserError(f"cannot train {model!r}; trainable models: {', '.join(TRAINABLE)}")
    if num_modes < 1:
        raise UserError(f"--modes {num_modes}: must be at least 1")
    prof = get_profile(profile)
    if decoder not in DECODERS:
        raise UserError(f"unknown decoder {decoder!r}; known: {', '.join(DECODERS)}")
    cfg = _model_config(model, prof, head_of(prof, head), num_modes, trajectory_set_sha="", epsilon_m=None,
                        fingerprint="", image_model=image_model, text_model=text_model, decoder=decoder,
                        finetune=finetune, lora=lora)
    tset = np.zeros((num_modes, 12, 2), dtype=np.float32) if decoder == "covernet" else None
    with torch.device("meta"):
        net = CoverNetModel(cfg, tset, pretrained=False)
    encoder = cfg.image if model == "image" else cfg.text  # the one that trains (joint: neither, see above)
    return {"model": model, "profile": profile, "head": cfg.head.kind, "decoder": decoder, "num_modes": num_modes,
            "image_encoder": cfg.image and cfg.image.model, "text_encoder": cfg.text and cfg.text.model,
            "finetune": "frozen" if is_joint(model) else finetune_mode(encoder),
            "lora": asdict(encoder.lora) if encoder.lora is not None else None,
            **net.parameter_counts()}
