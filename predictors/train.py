"""Training of the CoverNet image / text / joint predictors: profiles, the loop, checkpoints, resume, the default cache.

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
README for the measured time and accuracy cost. `architecture` builds the model
a profile would train without weights or data, to count its parameters.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from predictors.cache import code_digest
from predictors.covernet import HEADS, HeadConfig
from predictors.encoders import ImageEncoderConfig, TextEncoderConfig
from predictors.kinds import KINDS as TRAINABLE
from predictors.kinds import PROFILE_NAMES
from predictors.models import (PROMPT_OF_KIND, CoverNetModel, ModelConfig, load_model, read_config, save_checkpoint,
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
class Profile:
    """A named set of encoder, head and optimisation settings."""

    name: str
    image: ImageEncoderConfig
    text: TextEncoderConfig
    head: HeadConfig  # its kind is the default of --head
    blend_dim: int  # joint: width of the dense layer blending the frozen embeddings
    train: dict[str, TrainConfig] = field(default_factory=dict)  # per model kind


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


# --- the loop -------------------------------------------------------------------------------------


def _batches(n: int, batch_size: int, generator: torch.Generator | None) -> list[torch.Tensor]:
    order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
    return [order[s:s + batch_size] for s in range(0, n, batch_size)]


def evaluate_loss(model: CoverNetModel, samples: Samples, batch_size: int = 256) -> float:
    """Mean CoverNet loss over `samples` (eval mode, no gradients)."""
    model.eval()
    total, n = 0.0, 0
    with torch.inference_mode():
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
        resume: bool = False, extra: dict[str, Any] | None = None, progress: bool = True, device: str = "cpu") -> dict[str, Any]:
    """Train, validate each epoch, keep the best checkpoint in `out`; returns the training record."""
    from tqdm.auto import tqdm

    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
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
        torch.set_rng_state(opt_tensors["rng"])
        start = len(record["history"])
    for epoch in range(start, tcfg.epochs):
        t0 = time.perf_counter()
        model.train()
        gen = torch.Generator().manual_seed(seed * 100003 + epoch)
        batches = _batches(len(train.tokens), tcfg.batch_size, gen)
        bar = tqdm(batches, desc=f"train {model.config.model} epoch {epoch + 1}/{tcfg.epochs}", unit="batch",
                   disable=not progress, leave=False, mininterval=1.0)
        running, seen = 0.0, 0
        for idx in bar:
            _, loss = model([train.features[i] for i in idx], train.state[idx], train.future[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            running += loss.item() * len(idx)
            seen += len(idx)
            bar.set_postfix(loss=f"{running / seen:.3f}")
        bar.close()
        val_loss = evaluate_loss(model, val)
        seconds = time.perf_counter() - t0
        record["history"].append({"epoch": epoch + 1, "train_loss": running / max(seen, 1), "val_loss": val_loss, "seconds": seconds})
        record["train_seconds"] += seconds
        improved = record["best_val_loss"] is None or val_loss < record["best_val_loss"]
        if improved:
            record["best_val_loss"], record["best_epoch"] = val_loss, epoch + 1
        if progress:
            print(f"  {model.config.model} epoch {epoch + 1}/{tcfg.epochs}: train loss {running / max(seen, 1):.4f}, "
                  f"val loss {val_loss:.4f}{' (best)' if improved else ''}", flush=True)
        if improved:
            save_checkpoint(out, model, extra={**(extra or {}), "training": _public(record)})
        # the last state, for --resume
        opt_tensors, opt_meta = _optimizer_tensors(opt)
        save_checkpoint(out, model, weights_name="last.safetensors")
        tensors = {f"opt.{k}": v for k, v in opt_tensors.items()}
        tensors["rng"] = torch.get_rng_state()
        with replacing(out / "last_optimizer.safetensors") as tmp:
            save_file(tensors, str(tmp))
        record["optimizer"], record["scheduler"] = opt_meta, sched.state_dict()
        _write_json(state_path, record)
    record["finished"] = True
    _write_json(state_path, record)
    # the final record goes into the kept checkpoint's config too
    cfg = read_config(out)
    cfg["training"] = _public(record)
    _write_json(out / "config.json", cfg)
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


def _model_config(kind: str, profile: Profile, head: HeadConfig, num_modes: int, trajectory_set_sha: str,
                  epsilon_m: float | None, fingerprint: str, image_model: str | None, text_model: str | None) -> ModelConfig:
    image = replace(profile.image, model=image_model) if image_model else profile.image
    if image_model and image_model != "efficientnet-lite0" and image.frozen_blocks > 0:
        image = replace(image, frozen_blocks=-1)  # transformers image models freeze all or nothing
    text = replace(profile.text, model=text_model) if text_model else profile.text
    text = replace(text, prompt=PROMPT_OF_KIND.get(kind, "bezier"))
    return ModelConfig(model=kind, num_modes=num_modes, trajectory_set_sha=trajectory_set_sha, epsilon_m=epsilon_m,
                       image=image if kind in ("image", "joint") else None,
                       text=text if kind != "image" else None,
                       head=head, blend_dim=profile.blend_dim if kind == "joint" else 0,
                       profile=profile.name, data_fingerprint=fingerprint)


def default_folder(kind: str, profile: str, tset_sha: str, fingerprint: str, overrides: dict[str, Any] | None = None) -> Path:
    """cache_dir()/checkpoints/<model>-<profile><settings hash>-<set hash>-<data fingerprint>[-<overrides hash>].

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
    parts = ("image", "text", "joint") if kind == "joint" else (kind,)
    # a covernet head hashes as before heads had kinds, so the checkpoints trained then keep their folders
    head = {k: v for k, v in asdict(profile.head).items() if (k, v) != ("kind", "covernet")}
    relevant = {"head": head, "train": {p: asdict(profile.train[p]) for p in parts if p in profile.train}}
    if kind in ("image", "joint"):
        relevant["image"] = asdict(profile.image)
    if kind != "image":
        relevant["text"] = asdict(profile.text)
    if kind == "joint":
        relevant["blend_dim"] = profile.blend_dim
    # the code that turns Scenes into the model's inputs: a changed prompt or raster must not reuse a model
    # trained on the old one
    relevant["inputs"] = [code_digest(f"simeval.representations.{m}") for m in _INPUT_MODULES[kind]]
    return sha256_hex(json.dumps(relevant, sort_keys=True, default=str), length=6)


_INPUT_MODULES = {"image": ("raster",), "text": ("prompts",), "text-discrete": ("prompts",), "joint": ("raster", "prompts")}


def is_finished(folder: Path) -> bool:
    """True when `folder` holds a finished training run (its best checkpoint and a finished train_state.json)."""
    state = folder / "train_state.json"
    return (folder / "config.json").is_file() and state.is_file() and json.loads(state.read_text()).get("finished", False)


def data_fingerprint(train_source: SceneSource, selection_source: SceneSource) -> str:
    """The identity of the data a checkpoint is made from: its training and its selection split."""
    return sha256_hex(train_source.fingerprint, selection_source.fingerprint, length=16)


def train(model: str, train_source: SceneSource, selection_source: SceneSource, profile: str = "default",
          modes: int | None = None, epsilon: float | None = None, epochs: int | None = None,
          batch_size: int | None = None, device: str = "cpu", out: str | Path | None = None, resume: bool = False,
          seed: int = 0, image_model: str | None = None, text_model: str | None = None, max_train: int | None = None,
          max_val: int | None = None, trajectory_set: str | Path | None = None, head: str | None = None,
          parts: dict[str, Path] | None = None, progress: bool = True, map_chunks: MapChunks | None = None) -> Path:
    """Train `model` on `train_source`, keep the epoch of least loss on `selection_source`; returns the checkpoint
    folder (that epoch).

    The sources are any `simeval.source.SceneSource` (tokens, scene(token), fingerprint), with disjoint scenes;
    the split results are reported on must be a third one.
    The trajectory set is `predictors.trajectory_sets.select_trajectory_set`: an official nuScenes pickle given as
    `trajectory_set` (read with the restricted unpickler); for --modes (default 64) the official file in the cache
    folder when it is there; else the greedy cover of the training futures for --modes / --epsilon.
    `head` ("linear" or "covernet", predictors.covernet.HEADS) replaces the profile's kind of head.
    `joint` needs `parts`: the checkpoint folders of its trained image and text models (same data, set and
    profile), whose encoders it freezes. Without `out` the checkpoint goes to the default cache folder
    (`default_folder`). `map_chunks` runs the frozen-feature extraction (`collect`).
    """
    if model not in TRAINABLE:
        raise UserError(f"cannot train {model!r}; trainable models: {', '.join(TRAINABLE)}")
    prof = get_profile(profile)
    head_cfg = head_of(prof, head)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available here (use --device cpu)")
    tcfg = prof.train[model]
    overrides = {k: v for k, v in dict(epochs=epochs, batch_size=batch_size, max_train=max_train, max_val=max_val).items()
                 if v is not None}
    tcfg = replace(tcfg, **overrides)
    if tcfg.epochs < 1 or tcfg.batch_size < 1:
        raise UserError(f"--epochs and --batch-size must be positive, got {tcfg.epochs} and {tcfg.batch_size}")
    if model == "joint" and not parts:
        raise UserError("training joint needs the checkpoint folders of its trained image and text parts")
    torch.manual_seed(seed)
    train_src, selection_src = train_source, selection_source
    tset = select_trajectory_set(train_src, modes, epsilon, trajectory_set)
    fingerprint = data_fingerprint(train_src, selection_src)
    cfg = _model_config(model, prof, head_cfg, len(tset), tset.sha, tset.epsilon_m, fingerprint, image_model, text_model)
    key = folder_overrides(prof, seed=seed, image_model=image_model, text_model=text_model, head=head, **overrides)
    folder = Path(out) if out is not None else default_folder(model, profile, tset.sha, fingerprint, key)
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

    t_start = time.perf_counter()
    if model == "joint":
        mdl, cfg = _joint_model(cfg, tset, parts)
    else:
        mdl = CoverNetModel(cfg, tset.trajectories)
    mdl.to(device)
    n_total = len(train_src.tokens)
    tr_tokens = subset(train_src.tokens, tcfg.max_train, seed)
    va_tokens = subset(selection_src.tokens, tcfg.max_val, seed)
    if progress:
        print(f"simeval train: {model} ({profile} profile) on {len(tr_tokens)} of {n_total} training samples "
              f"({train_src.split}), {len(va_tokens)} selection samples ({selection_src.split}), {len(tset)} trajectories "
              f"({tset.source}) -> {folder}", flush=True)
    _write_json(folder / "train_request.json", {"model": cfg.to_json(), "train": asdict(tcfg), "seed": seed})
    t0 = time.perf_counter()
    tr = collect(mdl, train_src, tr_tokens, f"{model}: features of the training samples", progress, map_chunks=map_chunks)
    va = collect(mdl, selection_src, va_tokens, f"{model}: features of the selection samples", progress, map_chunks=map_chunks)
    feature_seconds = time.perf_counter() - t0
    extra = {"data": {"train_samples": len(tr.tokens), "val_samples": len(va.tokens), "train_split_size": n_total,
                      "dataroot": str(getattr(train_src, "dataroot", "")), "version": getattr(train_src, "version", None),
                      "train_split": train_src.split, "selection_split": selection_src.split,
                      "future_speed_mps_p1_p99": future_speed_range_mps(tr.future.numpy())},
             "train_config": asdict(tcfg), "seed": seed, "trajectory_set": {"sha": tset.sha, "size": len(tset),
                                                                            "epsilon_m": tset.epsilon_m, "source": tset.source,
                                                                            "label": tset.label}}
    record = fit(mdl, tr, va, tcfg, folder, seed=seed, resume=resume, extra=extra, progress=progress, device=device)
    total = time.perf_counter() - t_start
    cfg_json = read_config(folder)
    cfg_json["training"].update({"feature_seconds": feature_seconds, "total_seconds": total})
    _write_json(folder / "config.json", cfg_json)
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
              ("head", prev.head.kind, cfg.head.kind),
              ("data", prev.data_fingerprint, cfg.data_fingerprint), ("profile", prev.profile, cfg.profile)]
    for what, a, b in checks:
        if a != b:
            raise UserError(f"{folder}: the run there was started for {what} {a!r}, not {b!r}; choose another --out")
    if old.get("train") != asdict(tcfg):
        raise UserError(f"{folder}: the run there used training settings {old.get('train')}, not {asdict(tcfg)}; "
                        "resume with the same settings or choose another --out")


def _joint_model(cfg: ModelConfig, tset: TrajectorySet, parts: dict[str, Path]) -> tuple[CoverNetModel, ModelConfig]:
    """The joint model built on its trained image and text parts (checkpoint folders), encoders frozen."""
    part_models = {part: load_model(parts[part], device="cpu", model=part, trajectory_set=tset)[0]
                   for part in ("image", "text")}
    cfg = replace(cfg, image=part_models["image"].config.image, text=part_models["text"].config.text,
                  parts={p: f"{Path(f).name}@{_weights_digest(f)}" for p, f in parts.items()})
    model = CoverNetModel(cfg, tset.trajectories)
    model.image.load_state_dict(part_models["image"].image.state_dict())
    model.text.load_state_dict(part_models["text"].text.state_dict())
    model.image.requires_grad_(False)
    model.text.requires_grad_(False)
    return model, cfg


def _weights_digest(folder: Path) -> str:
    return file_sha256_hex(Path(folder) / "model.safetensors")


def folder_overrides(profile: Profile, seed: int = 0, image_model: str | None = None, text_model: str | None = None,
                     head: str | None = None, **settings: Any) -> dict[str, Any]:
    """The settings that differ from the profile's defaults: they become part of the default folder's name."""
    out = {k: v for k, v in settings.items() if v is not None}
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
                 image_model: str | None = None, text_model: str | None = None) -> dict[str, Any]:
    """What `train` would build for `model`, built from the encoders' published configurations on the meta device
    (no weights, no data, no hub, nothing allocated) with the head sized for `num_modes` trajectories: the
    model's settings and its parameter counts (CoverNetModel.parameter_counts). A joint model's encoders are the
    profile's, frozen, as its trained parts would give them."""
    if model not in TRAINABLE:
        raise UserError(f"cannot train {model!r}; trainable models: {', '.join(TRAINABLE)}")
    if num_modes < 1:
        raise UserError(f"--modes {num_modes}: must be at least 1")
    prof = get_profile(profile)
    cfg = _model_config(model, prof, head_of(prof, head), num_modes, trajectory_set_sha="", epsilon_m=None,
                        fingerprint="", image_model=image_model, text_model=text_model)
    with torch.device("meta"):
        net = CoverNetModel(cfg, np.zeros((num_modes, 12, 2), dtype=np.float32), pretrained=False)
    return {"model": model, "profile": profile, "head": cfg.head.kind, "num_modes": num_modes,
            "image_encoder": cfg.image and cfg.image.model, "text_encoder": cfg.text and cfg.text.model,
            **net.parameter_counts()}
