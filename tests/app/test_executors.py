"""The executors (simeval.app.executors): the same bytes from every backend and worker count, a failing task
retried once and then recorded, --resume across backends, one-line errors for a cluster that is not there, a
cluster already running joined, a stale record of a dead one ignored. Most Ray tests run on the session's local
2-CPU cluster (conftest.ray_cluster); those of other clusters run `simeval` in a process of its own."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

import predictors.train as T
from simeval.app import zoo
from simeval.app.cli import main
from simeval.app import executors
from simeval.app.executors import LocalExecutor, ProcessExecutor, RayExecutor, TaskFailed, _reachable, make_executor
from simeval.app.executors import worker_threads, workers_pay_off

VERSION = "v1.0-trainval"
# each kind of worker once (processes with 1 worker is local; one Ray actor is two less the spreading)
BACKENDS = [("local", 1), ("processes", 2), ("ray", 2)]
# replay with a learned model on each kind of worker; highway's rows on Ray are test_resume_continues_a_processes_run_on_ray's
# (processes, then processes and ray, byte for byte), in worker processes test_closed_loop.test_workers_give_the_same_rows_as_serial's
REPLAY_BACKENDS = BACKENDS


@pytest.fixture(scope="module", autouse=True)
def _pickled_by_value():
    # the tasks below are this module's functions: Ray ships them by value (its workers cannot import a test file)
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def _backend_args(backend: str, workers: int) -> list[str]:
    return ["--backend", backend, "--workers", str(workers)]


@pytest.fixture
def workers_always(monkeypatch):
    """The processes backend starts its workers at once, whatever the work's size: these tests are about what the
    workers return (the few short items here would otherwise all run in the calling process)."""
    monkeypatch.setattr(executors, "POOL_START_S", 0.0)


def test_replay_episodes_are_byte_identical_on_every_backend(ray_cluster, text_checkpoint, small_dataroot, tmp_path,
                                                             workers_always):
    replay = {}
    for backend, workers in REPLAY_BACKENDS:
        rp = tmp_path / f"rp-{backend}-{workers}"
        assert main(["replay", "--model", "text", "--checkpoint", str(text_checkpoint), "--baselines", "lane-idm",
                     "--episodes", "2", "--horizon", "3", "--dataroot", str(small_dataroot), "--version", VERSION,
                     "--out", str(rp)] + _backend_args(backend, workers)) == 0
        replay[backend, workers] = (rp / "episodes.jsonl").read_bytes(), {
            p.name: p.read_bytes() for p in sorted((rp / "traces").iterdir())}  # and the traces, one per row
    reference = replay["local", 1]
    rows = [json.loads(line) for line in reference[0].decode().splitlines()]
    assert len(rows) == 4 and all(r["error"] is None for r in rows)  # two policies on two episodes
    assert sorted(f"traces/{name}" for name in reference[1]) == sorted(r["trace"] for r in rows)
    for key, got in replay.items():
        assert got == reference, key


def test_open_loop_submissions_and_metrics_are_byte_identical_on_every_backend(ray_cluster, text_checkpoint,
                                                                              small_dataroot, tmp_path, workers_always):
    import csv

    def stable_metrics(folder: Path) -> tuple:
        """metrics.json's models and metrics.csv's rows, less the wall time (and the run's creation time)."""
        models = json.loads((folder / "metrics.json").read_text())["models"]
        rows = list(csv.DictReader((folder / "metrics.csv").open()))
        for row in models + rows:
            row.pop("seconds")
        return json.dumps(models), json.dumps(rows)

    outputs = {}
    for backend, workers in BACKENDS:  # three batches: each worker's first, and a second for one of them
        out = tmp_path / f"nu-{backend}-{workers}"
        assert main(["nuscenes", "--model", "text", "--checkpoint", str(text_checkpoint), "--dataroot", str(small_dataroot),
                     "--version", VERSION, "--limit", "12", "--batch-size", "4", "--open-loop-only",
                     "--no-baselines",  # the learned model's rows: cv and oracle would start two more pools each
                     "--out", str(out)] + _backend_args(backend, workers)) == 0
        outputs[backend, workers] = ((out / "submission_text.json").read_bytes(), stable_metrics(out))
    for key, got in outputs.items():
        assert got == outputs["local", 1], key


def test_data_generate_writes_the_same_bytes_on_ray_and_locally(ray_cluster, small_dataroot, tmp_path, capsys):
    # locally: the session's dataroot, generate_dataset's own bytes of these scenes and seed (the local backend's,
    # test_generate.test_same_seed_same_bytes_parallel_or_not); generating them again here would only repeat it
    from conftest import SMALL_DATAROOT_SCENES
    from scenarios.embedded.generate import dataset_digest

    out = tmp_path / "ray"
    assert main(["data", "generate", "--out", str(out), "--scenes", str(SMALL_DATAROOT_SCENES), "--seed", "0",
                 "--backend", "ray", "--workers", "2"]) == 0
    assert dataset_digest(out) == dataset_digest(small_dataroot)


def test_frozen_features_are_the_same_on_ray_and_locally(ray_cluster, text_checkpoint, train_source):
    import torch

    model = zoo.load_predictor("text", str(text_checkpoint)).model
    tokens = train_source.tokens[:20]
    local = T.collect(model, train_source, tokens, "features", progress=False, chunk=8)
    with RayExecutor(2) as executor:
        remote = T.collect(model, train_source, tokens, "features", progress=False, chunk=8,
                           map_chunks=executor.map_or_raise)
    assert remote.tokens == local.tokens and len(local.tokens) > 0
    assert all(torch.equal(a, b) for a, b in zip(remote.features, local.features))
    assert torch.equal(remote.state, local.state) and torch.equal(remote.future, local.future)


# --------------------------------------------------------------------------- failures

def crash_once_then_square(item: tuple[str, int]) -> int:
    """Kills its worker the first time it sees an item (a marker file remembers), then returns the square; the
    item "always" kills its worker every time. In this process (the local backend) it raises instead."""
    marker, x = item
    if x < 0 or not Path(marker).exists():
        Path(marker).touch()
        if os.getpid() == PARENT:
            raise RuntimeError(f"task {x} failed")
        os._exit(3)
    return x * x


PARENT = os.getpid()


@pytest.mark.parametrize("backend", ["local", "processes", "ray"])
def test_a_failing_task_is_retried_once_then_recorded_and_the_rest_go_on(backend, request, tmp_path, workers_always):
    if backend == "ray":
        request.getfixturevalue("ray_cluster")
    items = [(str(tmp_path / f"{i}"), x) for i, x in enumerate([2, 3, -1, 4])]
    with make_executor(backend, 2) as executor:
        results = list(executor.map(crash_once_then_square, items))
    assert results[:2] == [4, 9] and results[3] == 16  # each failed once and ran again
    assert isinstance(results[2], TaskFailed) and results[2].error  # failed twice: recorded, not raised
    if backend == "ray":
        return  # map_or_raise is the base class's, over map: checked on the in-process and process backends
    with make_executor(backend, 2) as executor, pytest.raises(RuntimeError, match="task 3 of 4 failed twice"):
        list(executor.map_or_raise(crash_once_then_square, items))


def test_resume_continues_a_processes_run_on_ray(ray_cluster, tmp_path, workers_always):
    # the whole processes run is the reference (its rows are serial ones: test_closed_loop's
    # test_workers_give_the_same_rows_as_serial), then that run cut after its first episode is resumed on Ray
    base = ["highway", "--model", "cv", "--baselines", "--episodes", "2"]
    cut = tmp_path / "cut"
    assert main(base + ["--backend", "processes", "--workers", "2", "--out", str(cut)]) == 0
    whole = (cut / "episodes.jsonl").read_bytes()
    whole_traces = {p.name: p.read_bytes() for p in sorted((cut / "traces").iterdir())}
    lines = whole.decode().splitlines()
    second_trace = cut / json.loads(lines[1])["trace"]
    (cut / "episodes.jsonl").write_text(lines[0] + "\n" + lines[1][:20])  # interrupted after one episode, mid-write
    second_trace.unlink()  # and before the second one's trace was written: Ray's actor must write it
    assert main(base + ["--backend", "ray", "--workers", "2", "--out", str(cut), "--resume"]) == 0
    assert (cut / "episodes.jsonl").read_bytes() == whole
    # the traces too, one per row: the processes run's kept one, the Ray actor's new one
    traces = {p.name: p.read_bytes() for p in sorted((cut / "traces").iterdir())}
    assert traces == whole_traces and len(traces) == 2


def busy_then_pid(cpu_s: float) -> int:
    """Computes for `cpu_s` of this process's CPU time, then returns its pid."""
    end = time.process_time() + cpu_s
    while time.process_time() < end:
        pass
    return os.getpid()


def test_two_cv_episodes_on_the_default_backend_start_no_worker_process(tmp_path):
    import threading

    import psutil

    from simeval.app.episodes import EpisodeSpec
    from simeval.app.runs import run_episodes

    started: set[str] = set()  # the command lines of every process started while the episodes run
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            with contextlib.suppress(psutil.Error):
                started.update(" ".join(p.cmdline()) for p in psutil.Process().children(recursive=True))
            time.sleep(0.01)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        with make_executor() as executor:  # the default backend and workers: processes, 2 on 2 cores
            assert (executor.backend, executor.workers) == ("processes", 2)
            rows = run_episodes([EpisodeSpec("cv", seed=s, max_steps=20) for s in (0, 1)], tmp_path / "episodes.jsonl",
                                executor, progress=False)
    finally:
        done.set()
        watcher.join()
    assert [r["error"] for r in rows] == [None, None]
    assert not [c for c in started if "multiprocessing" in c], started  # no forkserver, worker or resource tracker


def busy_here_then_pid(item: tuple[float, int]) -> int:
    """In the calling process (the item's pid) `busy_then_pid` and a second more of wall time: the items there
    outlast any pool's start; in a worker only its pid (a worker imports this module: PARENT is its own pid)."""
    cpu_s, caller = item
    if os.getpid() != caller:
        return os.getpid()
    busy_then_pid(cpu_s)
    time.sleep(1.0)
    return caller


def _worker_processes() -> list[str]:
    """The command lines of this process's multiprocessing children (forkserver, workers, resource tracker)."""
    import psutil

    found = []
    for child in psutil.Process().children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if "multiprocessing" in " ".join(child.cmdline()) and child.status() != psutil.STATUS_ZOMBIE:
                found.append(" ".join(child.cmdline()))
    return found


@pytest.fixture
def cold_forkserver():
    """No forkserver runs (an earlier map's is ended): a pool's start then waits seconds for its imports."""
    executors._stop_pools([])
    yield
    executors._stop_pools([])


def test_the_workers_start_in_the_background_and_take_the_items_not_begun(cold_forkserver):
    # 0.3 s CPU each against a 0.2 s start: after the first, 59 left * 0.3 s > 0.2 s: the pool starts in the
    # background while this process runs on (each item here lasts 1.3 s), then the workers take what is left
    with ProcessExecutor(2, pool_start_s=0.2) as executor:
        pids = list(executor.map(busy_here_then_pid, [(0.3, os.getpid())] * 60))
    here = next(i for i, pid in enumerate(pids) if pid != os.getpid())
    assert here >= 2  # the caller went on while the pool started (it waited for it before)
    assert os.getpid() not in pids[here:] and len(set(pids[here:])) == 2  # then only the two workers
    # cheap items against the same start: all here, no process started
    with ProcessExecutor(2, pool_start_s=0.2) as executor:
        assert list(executor.map(busy_then_pid, [0.01] * 4)) == [os.getpid()] * 4


def test_items_that_run_out_before_the_workers_are_ready_stop_them_and_the_next_pool_starts(cold_forkserver):
    # the start begins after the first item (2 left * 0.3 s > 0.1 s) but the forkserver's imports outlast the rest
    with ProcessExecutor(2, pool_start_s=0.1) as executor:
        assert list(executor.map(busy_then_pid, [0.3] * 3)) == [os.getpid()] * 3
        assert _worker_processes() == []  # stopped, the forkserver and the processes it was forking included
        # the next map's workers start (a child cut short once kept the forkserver, and the next pool, waiting)
        pids = list(ProcessExecutor(2, pool_start_s=0.0).map(busy_then_pid, [0.05] * 4))
    assert os.getpid() not in pids and len(set(pids)) == 2


def raise_interrupt_on_the_third(item: tuple[int, int]) -> int:
    """Computes 0.2 s; the third item raises KeyboardInterrupt in the calling process (the item's pid), as a
    SIGINT handler does."""
    index, caller = item
    busy_then_pid(0.2)
    if index == 2 and os.getpid() == caller:
        raise KeyboardInterrupt
    return index


def test_an_interrupt_while_the_pool_starts_in_the_background_stops_every_process(cold_forkserver):
    executor = ProcessExecutor(2, pool_start_s=0.1)
    results = executor.map(raise_interrupt_on_the_third, [(i, os.getpid()) for i in range(20)])
    assert [next(results), next(results)] == [0, 1]  # the pool is starting now (its forkserver imports)
    assert _worker_processes() != []
    stopping = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        next(results)
    assert time.monotonic() - stopping < 10.0  # the promise of an interrupted run (test_signals)
    assert _worker_processes() == []
    assert executor._running == []


def test_a_pool_whose_start_fails_leaves_every_item_to_the_caller(capsys):
    def local_square(x: int) -> int:  # a local function does not pickle: no worker can bind it
        time.sleep(0.2)  # the items outlast the start's failure
        return x * x

    for pool_start_s in (0.0, 1e-9):  # started at once, and in the background after the first item
        with ProcessExecutor(2, pool_start_s=pool_start_s) as executor:
            assert list(executor.map(local_square, [1, 2, 3, 4])) == [1, 4, 9, 16]
        err = capsys.readouterr().err
        assert "the worker processes did not start" in err and len(err.strip().splitlines()) == 1, err
    assert _worker_processes() == []


def test_workers_pay_off_when_they_start_and_finish_before_the_work_here_runs_out():
    # items of one thread (2 s CPU and wall), 2 workers, a 6 s start: 5 left take 10 s here; the workers are ready
    # at 6 s (1.5 items done here meanwhile at half pace), then take the other 3.5 at 1 s each: 9.5 s
    assert workers_pay_off(items_left=5, item_cpu_s=2.0, item_wall_s=2.0, workers=2, start_s=6.0)
    assert not workers_pay_off(items_left=4, item_cpu_s=2.0, item_wall_s=2.0, workers=2, start_s=6.0)  # 8 s: 8.5 s
    assert not workers_pay_off(items_left=100, item_cpu_s=2.0, item_wall_s=2.0, workers=1, start_s=0.0)  # one worker
    assert workers_pay_off(items_left=2, item_cpu_s=0.01, item_wall_s=0.01, workers=2, start_s=0.0)  # a free start
    # on a busy machine the items' wall time stretches with the start's: the choice is the idle one's
    assert workers_pay_off(5, 2.0, 4.0, 2, 6.0) and not workers_pay_off(2, 2.0, 4.0, 2, 6.0)


def test_workers_do_not_pay_off_for_items_that_use_every_core_here():
    # torch on both threads here (CPU = 2 x wall): two workers of one thread each are no faster, whatever the work
    assert not workers_pay_off(items_left=10_000, item_cpu_s=4.0, item_wall_s=2.0, workers=2, start_s=0.5)
    # 1.5 cores (a learned predictor's episode: torch and Python): a worker item costs 0.75 of one here, and the
    # 6 s start pays from 8 items (2 s each: 16 s here, 6 + (16 - 3) * 0.75 = 15.75 s with the workers)
    assert not workers_pay_off(items_left=7, item_cpu_s=3.0, item_wall_s=2.0, workers=2, start_s=6.0)
    assert workers_pay_off(items_left=8, item_cpu_s=3.0, item_wall_s=2.0, workers=2, start_s=6.0)


def test_a_load_each_worker_repeats_counts_as_the_start_not_as_the_items():
    def pool(with_setups: bool, pool_start_s: float) -> "executors._PoolStart":
        start = executors._PoolStart(abs, list(range(21)), 2, pool_start_s, with_setups=with_setups)
        start.cpu0, start.wall0, start.setup0 = time.process_time(), time.perf_counter(), executors.setup_seconds()
        start.claimed = 1  # the caller's first item, below
        return start

    before = executors.setup_seconds()[0]
    starts = [pool(False, 0.05), pool(False, 0.5), pool(True, 0.05)]
    with executors.worker_setup():  # the first item loads its predictor (a joint model its parts: counted once)
        with executors.worker_setup():
            busy_then_pid(0.5)
    busy_then_pid(0.01)  # then runs: 20 items left of 0.01 s
    assert 0.45 < executors.setup_seconds()[0] - before < 0.75
    # the item's pace leaves the load out: 20 x 0.01 s outweighs a 0.05 s start, not a 0.5 s one (with the load
    # in the pace, 20 x 0.51 s outweighed both)
    assert starts[0]._worth_starting() is True
    assert starts[1]._worth_starting() is False
    # and each worker repeats the load: the default's start is 0.05 s + this process's loads (>= 0.5 s)
    assert starts[2]._worth_starting() is False


def test_a_load_still_running_is_not_the_items_pace():
    # the pool's thread looks every 0.1 s, so it sees the first item while it loads its predictor (seconds): the
    # CPU time of that load is not the item's, though the load has not ended yet
    start = executors._PoolStart(abs, list(range(21)), 2, 0.05)
    start.cpu0, start.wall0, start.setup0 = time.process_time(), time.perf_counter(), executors.setup_seconds()
    start.claimed = 1
    with executors.worker_setup():
        busy_then_pid(0.3)
        assert start._worth_starting() is False  # 20 items x 0.3 s would outweigh the start
    busy_then_pid(0.05)
    assert start._worth_starting() is True  # 20 x 0.05 s does


def test_each_worker_gets_its_share_of_the_cores():
    assert [worker_threads(2, w) for w in (1, 2, 3)] == [2, 1, 1]
    assert worker_threads(16, 4) == 4
    assert LocalExecutor().workers == 1 and ProcessExecutor(2).workers == 2


@pytest.mark.parametrize("args, message", [
    (["--backend", "ray", "--ray-address", "ray://127.0.0.1:1"], "no Ray cluster answers there"),
    (["--backend", "ray", "--ray-address", "nonsense"], "expected auto or ray://HOST:PORT"),
    (["--backend", "processes", "--ray-address", "auto"], "--ray-address is for --backend ray"),
])
def test_a_cluster_that_is_not_there_is_one_line_and_exit_2(args, message, tmp_path, capsys):
    rc = main(["highway", "--model", "cv", "--episodes", "1", "--out", str(tmp_path / "x")] + args)
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_ray_client_comes_with_the_ray_extra():
    """`--ray-address ray://HEAD_IP:10001` (README) is Ray Client, which needs ray[client] (grpcio)."""
    import tomllib

    extras = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(r.startswith("ray[client]") for r in extras["ray"]) and any(r.startswith("ray[client]") for r in extras["test"])
    import ray.util.client.worker  # noqa: F401 -- imports grpc


# --------------------------------------------------------------------------- clusters of other processes

JOIN = ("from simeval.app.executors import RayExecutor\n"
        "with RayExecutor(1) as executor:\n"
        "    print(executor.started, list(executor.map(abs, [-2, 3])))")  # joined (False) or started (True)


def _python(code: str, env: dict[str, str], timeout_s: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout_s)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def ray_env():
    """The environment with a Ray temp folder of this test's own (RAY_TMPDIR; short, for Ray's socket paths): its
    ray_current_cluster record is not the machine's."""
    folder = tempfile.mkdtemp(prefix="rt", dir="/tmp")
    yield {**os.environ, "RAY_TMPDIR": folder}
    shutil.rmtree(folder, ignore_errors=True)


def test_backend_ray_joins_the_cluster_already_running_and_says_so(ray_env):
    ray_cli = str(Path(sys.executable).with_name("ray"))
    head = subprocess.Popen([ray_cli, "start", "--head", "--block", "--num-cpus", "1", "--include-dashboard=false",
                             f"--port={_free_port()}", "--disable-usage-stats"], env=ray_env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        record = Path(ray_env["RAY_TMPDIR"]) / "ray" / "ray_current_cluster"
        deadline = time.monotonic() + 120
        while not record.is_file():
            assert head.poll() is None and time.monotonic() < deadline, "ray start did not start"
            time.sleep(0.1)
        done = _python(JOIN, ray_env)
    finally:
        head.terminate()  # `ray start --block` stops its cluster on SIGTERM; what is left goes with its session
        try:
            head.wait(timeout=30)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(head.pid, signal.SIGKILL)
    assert done.returncode == 0 and done.stdout.split("\n")[0] == "False [2, 3]", done.stderr
    joined = [line for line in done.stderr.splitlines() if "joining the Ray cluster already running at" in line]
    assert len(joined) == 1 and record.read_text().strip() in joined[0], done.stderr


def test_backend_ray_starts_a_cluster_when_the_record_names_a_dead_one(ray_env):
    record = Path(ray_env["RAY_TMPDIR"]) / "ray" / "ray_current_cluster"
    record.parent.mkdir()
    record.write_text(f"127.0.0.1:{_free_port()}")  # what `ray start` leaves when its cluster was killed
    done = _python(JOIN, ray_env)
    assert done.returncode == 0 and done.stdout.split("\n")[0] == "True [2, 3]", done.stderr
    assert "joining" not in done.stderr


def test_a_port_that_is_open_but_no_rays_is_one_line_and_exit_2(tmp_path):
    """Ray would retry it for minutes, a GCS warning each time (from C++: seen only in a process of its own)."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()  # connections are accepted by the kernel, nothing answers them
        port = listener.getsockname()[1]
        command = subprocess.Popen([sys.executable, "-m", "simeval", "highway", "--model", "cv", "--episodes", "1",
                                    "--backend", "ray", "--ray-address", f"127.0.0.1:{port}", "--out", str(tmp_path / "x")],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:  # meanwhile the same port as Ray Client's (both wait out RAY_CONNECT_TIMEOUT_S for an answer)
            assert not _reachable(f"ray://127.0.0.1:{port}")  # Ray Client: a minute, then a UserWarning, otherwise
            _, stderr = command.communicate(timeout=60)
        finally:
            command.kill()
            command.wait()
        assert command.returncode == 2 and len(stderr.strip().splitlines()) == 1, stderr
        assert "no Ray cluster answers there" in stderr
