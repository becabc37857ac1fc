"""Shared test settings: headless rendering, an isolated cache folder per session, one small dataset and its sources."""
from __future__ import annotations

import os
import shutil
import tempfile

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

# Everything simeval caches (trajectory sets, feature caches, checkpoints, the embedded dataset) goes to
# `simeval.paths.cache_dir()`, which reads SIMEVAL_HOME on every call. Set it here, when pytest imports this
# file and before any test module is imported, so no test writes into the user's ~/.cache/simeval (or into
# a SIMEVAL_HOME of the calling shell). Removed again when the session ends.
SESSION_HOME = tempfile.mkdtemp(prefix="simeval-test-home-")
os.environ["SIMEVAL_HOME"] = SESSION_HOME
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", os.path.join(SESSION_HOME, "hypothesis"))  # not ./.hypothesis

VERSION = "v1.0-trainval"
SMALL_DATAROOT_SCENES = 10  # a few seconds to generate; >= 50 val tokens and some train tokens


def pytest_unconfigure(config):
    shutil.rmtree(SESSION_HOME, ignore_errors=True)


@pytest.fixture(scope="session")
def small_dataroot(tmp_path_factory):
    """Path of a small generated nuScenes-format dataroot (version v1.0-trainval), shared by the session."""
    from scenarios.embedded.generate import generate_dataset

    return generate_dataset(tmp_path_factory.mktemp("nuscenes") / "dataroot", scenes=SMALL_DATAROOT_SCENES, seed=0)


@pytest.fixture(scope="session")
def val_source(small_dataroot):
    """The NuScenesSource of the small dataroot's val split, shared by the session (read-only: do not mutate)."""
    import scenarios

    return scenarios.NuScenesSource(dataroot=small_dataroot, version=VERSION, split="val")


@pytest.fixture(scope="session")
def train_source(small_dataroot):
    """The NuScenesSource of the small dataroot's train split, shared by the session (read-only: do not mutate)."""
    import scenarios

    return scenarios.NuScenesSource(dataroot=small_dataroot, version=VERSION, split="train")
