"""Trajectory predictors: physics baselines, CoverNet-style image / text / joint models, training.

`load(name_or_checkpoint_path)` is the one entry point the harness uses: a
registry name (`cv`, `oracle`, `image`, `text`, `text-discrete`, `joint`; the
trained ones load their cached default checkpoint, training it first when it
is missing) or a checkpoint folder written by `simeval train`.
"""
from __future__ import annotations

from pathlib import Path

from predictors.base import Prediction, Predictor, create, names, register
from simeval.errors import UserError

__all__ = ["Prediction", "Predictor", "create", "names", "register", "load"]


def load(name_or_checkpoint_path: str | Path, **kw) -> Predictor:
    """A Predictor by registry name, or from a checkpoint folder.

    Keyword arguments go to the factory: for trained models by name `dataroot`,
    `version`, `modes`, `profile`, `device`; for a checkpoint folder `device`,
    `batch_size` and the expectations `model=`, `trajectory_set_sha=`, `prompt=`
    (a mismatch raises UserError saying which).
    """
    key = str(name_or_checkpoint_path)
    if key in names():
        return create(key, **kw)
    path = Path(key).expanduser()
    if path.is_dir():
        from predictors.models import load_checkpoint

        return load_checkpoint(path, **kw)
    raise UserError(f"unknown predictor {key!r}: not a checkpoint folder, and the known names are {', '.join(names())}")
