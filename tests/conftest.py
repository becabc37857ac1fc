"""Shared test settings: headless rendering, an isolated cache folder per session."""
from __future__ import annotations

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


SMALL_DATAROOT_SCENES = 10  # a few seconds to generate; >= 50 val tokens and some train tokens


@pytest.fixture(scope="session")
def small_dataroot(tmp_path_factory):
    """Path of a small generated nuScenes-format dataroot (version v1.0-trainval), shared by the session."""
    from scenarios.embedded.generate import generate_dataset

    return generate_dataset(tmp_path_factory.mktemp("nuscenes") / "dataroot", scenes=SMALL_DATAROOT_SCENES, seed=0)
