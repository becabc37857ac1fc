"""Shared test settings: headless rendering, an isolated cache folder per session, two small datasets (v1.0-trainval
and v1.0-mini) and their sources, and the tiny training profile that keeps training tests fast."""
from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest
from filelock import FileLock  # torch's, huggingface_hub's and ray's dependency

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
MINI_VERSION = "v1.0-mini"
TINY_TRAINING = {  # per model kind: a few samples and epochs, enough to see the loss move
    "image": {"epochs": 3, "batch_size": 16, "lr": 3e-3, "max_train": 48, "max_val": 24},
    "text": {"epochs": 3, "batch_size": 16, "lr": 3e-3, "max_train": 16, "max_val": 8},
    "text-discrete": {"epochs": 2, "batch_size": 16, "lr": 3e-3, "max_train": 8, "max_val": 8},
    "joint": {"epochs": 3, "batch_size": 16, "lr": 3e-3, "max_train": 16, "max_val": 8},
}
# a fine-tuning stage (--finetune lora|full) runs MiniLM's backward pass at every step: two epochs show the loss move
TINY_FINETUNING = {**TINY_TRAINING["text"], "epochs": 2}


def tiny_training_profile(**settings):
    """The default training profile shrunk for tests: TINY_TRAINING and TINY_FINETUNING (`settings` override them
    for every model kind), 64 px rasters, one trainable image block."""
    from dataclasses import replace

    import predictors.train as T

    prof = T.PROFILES["default"]
    tiny_text = T.TrainConfig(**{**TINY_FINETUNING, **settings})
    return replace(prof, image=replace(prof.image, image_size=64, frozen_blocks=14),
                   train={kind: T.TrainConfig(**{**tiny, **settings}) for kind, tiny in TINY_TRAINING.items()},
                   finetune={mode: replace(stage, train=tiny_text) for mode, stage in prof.finetune.items()})


def interrupt_training_in_epoch(monkeypatch, epoch: int = 2):
    """Make the next training run stop with KeyboardInterrupt when it selects after `epoch` (as Ctrl-C would
    there); returns the function that undoes it."""
    import predictors.train.loop as T  # the loop's module, where fit looks evaluate_loss up

    calls, real = {"n": 0}, T.evaluate_loss

    def interrupting(*a, **k):
        calls["n"] += 1
        if calls["n"] == epoch:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(T, "evaluate_loss", interrupting)
    return lambda: monkeypatch.setattr(T, "evaluate_loss", real)


@pytest.fixture()
def no_weights(monkeypatch):
    """Any attempt to read pre-trained weights or a tokenizer fails the test (dry runs build from configurations)."""
    import predictors.efficientnet_lite
    import predictors.encoders

    def refuse(*a, **k):
        raise AssertionError("a dry run read pre-trained weights")

    monkeypatch.setattr(predictors.encoders, "_from_pretrained", refuse)
    monkeypatch.setattr(predictors.efficientnet_lite, "load_pretrained", refuse)


def user_metrics_module(tmp_path, monkeypatch, name: str, source: str):
    """Write `source` as the user's module `name` under tmp_path/user, importable here and in worker processes
    (PYTHONPATH), with the metric registry's loaded plugins forgotten; returns its folder."""
    from simeval.metric import registry

    folder = tmp_path / "user"
    folder.mkdir()
    (folder / f"{name}.py").write_text(source)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("PYTHONPATH", f"{folder}:{os.environ.get('PYTHONPATH', '')}")
    monkeypatch.setattr(registry, "_LOADED", {})
    return folder


def dry_run(capsys, argv: list[str]) -> dict:
    """The JSON object `simeval train ARGV --dry-run` prints as its last line."""
    import json

    from simeval.app.cli import main

    assert main(["train", *argv, "--dry-run"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@contextlib.contextmanager
def trained_from_the_cli(dataroot, model_options: list[str]):
    """`simeval train MODEL_OPTIONS` on `dataroot` under the tiny training profile; yields the command-line options
    that name that cached default checkpoint (--dataroot and --version added) while the tiny profile stays in
    place, so the commands a test runs with them find it instead of training the real default."""
    import predictors.train as T
    from simeval.app.cli import main

    with pytest.MonkeyPatch.context() as m:
        m.setitem(T.PROFILES, "default", tiny_training_profile())
        argv = [*model_options, "--dataroot", str(dataroot), "--version", VERSION]
        assert main(["train", *argv]) == 0
        yield argv


# The test files that take longest, longest first: they start first, so under --dist worksteal the run ends on
# short tests, not on one worker finishing a long one while the other idles. Files not named keep their collection
# order after these.
SLOWEST_FIRST = (  # by their tests' seconds in `python -m pytest -q --durations=60` of 2026-12-24
    "tests/app/test_executors.py", "tests/app/test_closed_loop.py", "tests/predictors/test_lora.py",
    "tests/site/test_report.py", "tests/site/test_episode_page.py",  # (new: placed by their module fixtures' cost)
    "tests/test_readme.py", "tests/predictors/test_mtp.py", "tests/app/test_nothing_lost.py",
    "tests/app/test_replay.py", "tests/app/test_bad_inputs.py", "tests/scenarios/test_generate.py",
    "tests/app/test_finetune_cli.py", "tests/scenarios/test_scenario_log.py", "tests/app/test_signals.py",
    "tests/app/test_console_script.py", "tests/predictors/test_training_ddp.py",
    "tests/app/test_learned_closed_loop.py", "tests/app/test_mtp_cli.py", "tests/app/test_compare_cli.py",
    "tests/app/test_mini.py", "tests/app/test_videos.py", "tests/predictors/test_heads.py",
    "tests/app/test_data_stats.py", "tests/simeval/test_metric_registry.py", "tests/app/test_batched.py",
    "tests/app/test_zoo.py", "tests/scenarios/test_raster_parity.py", "tests/predictors/test_training.py",
)


@pytest.hookimpl(trylast=True)  # after pytest's own reordering by fixture scope, which keeps a file's order
def pytest_collection_modifyitems(items):
    rank = {path: i for i, path in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.partition("::")[0], len(rank)))  # stable: files stay whole


def pytest_unconfigure(config):
    shutil.rmtree(SESSION_HOME, ignore_errors=True)


def built_once(tmp_path_factory, name: str, build: Callable[[Path], Path]) -> Path:
    """What `build(folder)` returns (a path in that empty folder), built once for the whole test run: under
    pytest-xdist a session fixture runs in every worker, so the first worker to ask builds it into a folder all
    workers share, under a file lock the others wait on, and they reuse it (read-only: do not write into it)."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # one process: this session's own folder
        return build(tmp_path_factory.mktemp(name))
    shared = tmp_path_factory.getbasetemp().parent / name  # the run's folder, above each worker's basetemp
    built = shared.with_name(f"{name}.built")  # holds the path `build` returned; written last
    with FileLock(shared.with_name(f"{name}.lock")):
        if not built.is_file():
            shutil.rmtree(shared, ignore_errors=True)  # left by a worker whose build failed
            shared.mkdir()
            built.write_text(str(build(shared)))
    return Path(built.read_text())


@pytest.fixture(scope="session")
def small_dataroot(tmp_path_factory):
    """Path of a small generated nuScenes-format dataroot (version v1.0-trainval), built once for the test run
    (built_once: read-only)."""
    from scenarios.embedded.generate import generate_dataset

    return built_once(tmp_path_factory, "nuscenes",
                      lambda folder: generate_dataset(folder / "dataroot", scenes=SMALL_DATAROOT_SCENES, seed=0))


@pytest.fixture(scope="session")
def text_checkpoint(small_dataroot, tmp_path_factory):
    """A text model trained for seconds on the session dataset (frozen MiniLM, the head on 16 prompts): a learned
    predictor for closed-loop and executor tests."""
    from dataclasses import replace

    import predictors.train as T
    from simeval.app import zoo

    def train(folder: Path) -> Path:
        saved = T.PROFILES["default"]
        tiny = T.TrainConfig(epochs=2, batch_size=16, lr=3e-3, max_train=16, max_val=8)
        T.PROFILES["default"] = replace(saved, train={**saved.train, "text": tiny})
        try:
            return zoo.train_model("text", dataroot=small_dataroot, version=VERSION, out=folder / "text",
                                   progress=False)
        finally:
            T.PROFILES["default"] = saved

    return built_once(tmp_path_factory, "ckpt", train)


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


@pytest.fixture(scope="session")
def mini_dataroot(tmp_path_factory):
    """Path of a small v1.0-mini dataroot written by `simeval data generate --version v1.0-mini`, shared by the
    session: the ten official mini scenes in the tables, every generated scene (train / train_val / val ones too) in
    prediction_scenes.json, as in the real download."""
    import contextlib
    import io

    from scenarios.embedded.generate import least_scenes
    from simeval.app.cli import main

    def generate(folder: Path) -> Path:
        root = folder / "dataroot"
        with contextlib.redirect_stdout(io.StringIO()):
            assert main(["data", "generate", "--out", str(root), "--version", MINI_VERSION,
                         "--scenes", str(least_scenes(MINI_VERSION))]) == 0
        return root

    return built_once(tmp_path_factory, "nuscenes-mini", generate)


@pytest.fixture(scope="session")
def ray_cluster():
    """A local Ray cluster of 2 CPUs, started once for the session and shut down at its end; `--backend ray`
    without --ray-address joins it (simeval.app.executors.connect_ray) instead of starting its own."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


# the site tests (tests/site) open pages in headless Chromium, as a person's browser would
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def headless_chromium(page: Path, fragment: str = "", virtual_time_ms: int = 5000) -> tuple[str, list[str]]:
    """(the DOM after the page's scripts ran, its console lines) of headless Chromium opening `page` from file://.

    The console lines are console.log / error calls and uncaught exceptions: any is a defect of the page.
    virtual_time_ms: how long the page's timers may run (virtual time: an animation's frames, not the wall clock)."""
    assert CHROMIUM, "chromium is not installed (apt-get install chromium; .ci/run installs it)"
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        proc = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                               f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
                               f"--virtual-time-budget={virtual_time_ms}", "--dump-dom",
                               Path(page).resolve().as_uri() + fragment], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, [line for line in proc.stderr.splitlines() if ":CONSOLE" in line or "Uncaught" in line]
