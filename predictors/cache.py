"""Content-keyed on-disk cache of per-sample encoder outputs (frozen stages), so nothing frozen is computed twice.

A key is a sha1 of everything the value depends on: the encoder stage's
identity (model, weight digest, input size, frozen depth) and the input itself
(the prompt text, or a digest of the Scene plus the rasterizer's source code).
So a cached value is reused only when recomputing it would give the same
tensor; training, validation and later evaluation share it. Values are stored
as safetensors shards (no pickle) under `cache_dir()/features/<stage>/`.
"""
from __future__ import annotations

import hashlib
import pickle
import uuid
from functools import lru_cache
from pathlib import Path
from typing import Callable, Sequence

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from simeval.scene import Scene
from simeval.storage import replacing


def digest(*parts: str | bytes) -> str:
    """sha1 hex of the parts, separated so ("ab", "c") != ("a", "bc")."""
    h = hashlib.sha1()
    for p in parts:
        b = p.encode() if isinstance(p, str) else p
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


def scene_digest(scene: Scene) -> str:
    """sha1 of a Scene's full content (frozen dataclasses of arrays pickle deterministically)."""
    return digest(pickle.dumps(scene, protocol=4))


@lru_cache(maxsize=None)
def code_digest(module_name: str) -> str:
    """sha1 of the source files of a module or package: cached rasters are invalid once the code drawing them changes."""
    import importlib

    mod = importlib.import_module(module_name)
    files = [Path(mod.__file__)]
    if files[0].name == "__init__.py":
        files = sorted(files[0].parent.rglob("*.py"))
    return digest(*[f.read_bytes() for f in files])


def inputs_code_digest() -> str:
    """sha1 of the code that turns a Scene into a model's inputs: the representations and the geometry they use
    (the prompts' Bézier fit lives in simeval.geometry)."""
    return digest(code_digest("simeval.representations"), code_digest("simeval.geometry"))


MIN_WRITE = 16  # values per call below which nothing is written to disk
MAX_MEMO = 200_000  # values kept in memory per stage before the in-memory copy is dropped


class FeatureCache:
    """Tensors by key for one encoder stage; `root=None` is `cache_dir()/features`."""

    def __init__(self, identity: str, root: Path | None = None) -> None:
        if root is None:
            from simeval.paths import cache_dir

            root = cache_dir() / "features"
        self.identity = identity
        self.folder = Path(root) / digest(identity)[:16]
        self._index: dict[str, Path] | None = None
        self._memo: dict[str, torch.Tensor] = {}

    def _load_index(self) -> dict[str, Path]:
        if self._index is None:
            self._index = {}
            if self.folder.is_dir():
                for shard in sorted(self.folder.glob("*.safetensors")):
                    try:
                        with safe_open(str(shard), framework="pt") as f:
                            for k in f.keys():
                                self._index[k] = shard
                    except Exception:  # a shard cut short by an interruption: ignore it, values get recomputed
                        continue
        return self._index

    def get_many(self, keys: Sequence[str]) -> list[torch.Tensor | None]:
        index = self._load_index()
        out: list[torch.Tensor | None] = [self._memo.get(k) for k in keys]
        by_shard: dict[Path, list[int]] = {}
        for i, k in enumerate(keys):
            if out[i] is None and k in index:
                by_shard.setdefault(index[k], []).append(i)
        for shard, idxs in by_shard.items():
            with safe_open(str(shard), framework="pt") as f:
                for i in idxs:
                    out[i] = self._memo[keys[i]] = f.get_tensor(keys[i])
        return out

    def put_many(self, keys: Sequence[str], values: Sequence[torch.Tensor]) -> None:
        """Store values; fewer than MIN_WRITE stay in memory only (a driving policy predicting one scene per step
        would otherwise leave a file per step behind)."""
        if not keys:
            return
        tensors = {k: v.detach().cpu().contiguous() for k, v in zip(keys, values)}
        if len(tensors) < MIN_WRITE:
            if len(self._memo) > MAX_MEMO:
                self._memo.clear()
            self._memo.update(tensors)
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        name = f"part-{uuid.uuid4().hex}.safetensors"
        with replacing(self.folder / name) as tmp:
            save_file(tensors, str(tmp), metadata={"identity": self.identity[:1000]})
        index = self._load_index()
        for k, v in tensors.items():
            index[k] = self.folder / name
            self._memo[k] = v

    def fetch(self, keys: Sequence[str], compute: Callable[[list[int]], list[torch.Tensor]], chunk: int = 256) -> list[torch.Tensor]:
        """Values for `keys`; the missing ones come from `compute(indices)` (in chunks) and are stored.

        A key asked for more than once is computed once: a parked car's Bézier prompt is the same at every sample
        (no other agent is in it), and such repeats were 37 % of the embedded val split's first 64 prompts.
        """
        out = self.get_many(keys)
        first: dict[str, int] = {}  # missing key -> the index it is computed at
        for i, v in enumerate(out):
            if v is None:
                first.setdefault(keys[i], i)
        missing = list(first.values())
        for s in range(0, len(missing), chunk):
            idx = missing[s:s + chunk]
            values = compute(idx)
            self.put_many([keys[i] for i in idx], values)
            for i, v in zip(idx, values):
                out[i] = v
        for i, v in enumerate(out):
            if v is None:
                out[i] = out[first[keys[i]]]
        return out  # type: ignore[return-value]


_OPEN: dict[tuple[str, str], FeatureCache] = {}


def feature_cache(identity: str, root: Path | None = None) -> FeatureCache:
    """The process-wide FeatureCache of one stage (its index and values are loaded once per process)."""
    cache = FeatureCache(identity, root)
    key = (identity, str(cache.folder))
    return _OPEN.setdefault(key, cache)

