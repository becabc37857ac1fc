"""The scene-source interface: what training, evaluation and the checks need from anything that makes Scenes.

`scenarios.NuScenesSource` is the built-in one (real or embedded nuScenes through the devkit); a user's own
source only has to provide these members, and `simeval.checks.check_source` tells whether it does.
"""
from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

import numpy as np

from simeval.scene import Scene


@runtime_checkable
class SceneSource(Protocol):
    """Scenes of one split, addressed by token.

    tokens:      the split's tokens, in a fixed order (nuScenes: prediction tokens `instance_sample`).
    split:       the split's name (recorded in checkpoints).
    fingerprint: a short string that changes whenever the data change (keys caches and checkpoints).
    scene(token) -> Scene: the Scene of one token (ValueError or simeval.errors.UserError for an unknown one).
    future_xy(token) -> (12, 2) [m] agent-frame future, or None when shorter than 6 s: cheaper than
                 scene(token).future_xy when a source can read it without building the map.
    """

    tokens: Sequence[str]
    split: str

    @property
    def fingerprint(self) -> str: ...

    def scene(self, token: str) -> Scene: ...

    def future_xy(self, token: str) -> np.ndarray | None: ...
