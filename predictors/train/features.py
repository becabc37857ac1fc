"""Feature collection for training: the scenes of a split's tokens, their frozen-stage features (the model's input
object's, predictors.inputs; cached where frozen), agent states and futures, mapped over chunks of tokens.

A seeded `subset` serves every model kind, so smaller subsets are prefixes of larger ones. Scenes come through the
`simeval.source.SceneSource` interface; this package never opens a dataset itself.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch

from predictors.models import CoverNetModel, state_tensor
from simeval.errors import UserError
from simeval.scene import HISTORY_HZ, Scene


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

    def take(self, idx: Sequence[int]) -> "Samples":
        """The samples at positions `idx`, in that order."""
        idx = list(idx)
        return Samples([self.tokens[i] for i in idx], [self.features[i] for i in idx], self.state[idx], self.future[idx])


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


def future_speed_range_mps(futures: np.ndarray) -> list[float]:
    """[1st, 99th] percentile [m/s] of the step speeds of (N, 12, 2) agent-frame futures (from the origin at 2 Hz):
    the speeds a model has seen; closed loop reports the share of steps outside them (ood_speed_share)."""
    paths = np.concatenate([np.zeros((len(futures), 1, 2)), np.asarray(futures, dtype=np.float64)], axis=1)
    speeds = np.linalg.norm(np.diff(paths, axis=1), axis=2).ravel() * HISTORY_HZ
    return [round(float(v), 3) for v in np.percentile(speeds, [1, 99])]
