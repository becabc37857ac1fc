"""Executors: one interface that maps a function over work items in this process, in worker processes or on Ray.

`Executor.map(fn, items)` yields one result per item, in item order, whichever worker finished first: that is what
keeps episodes.jsonl, submissions and metrics byte-identical across backends and worker counts. A task that
raises (or whose worker dies) is run once more; when it fails again `map` yields a `TaskFailed` in its place and
goes on with the others, so a caller decides what a failure means (an episode error row, or a stopped run).

Backends (`--backend`): `local` runs in this process; `processes` in a forkserver process pool on this machine,
started in the background only when the work is worth its start (`workers_pay_off`: the caller runs items itself,
one at a time; once the items not yet begun, at its pace per item so far, would take it longer than the workers
take to start and then run them, the pool starts in a thread while the caller runs on, and takes the items not yet
begun when its workers are ready; the start is POOL_START_S and every load each worker repeats, `worker_setup`); `ray` in Ray
actors on a Ray cluster (`--ray-address`, or a local cluster started for the run). A worker binds the
function once (a process-pool initializer, an actor method), then is fed items: a predictor that the function
loads through `simeval.app.zoo.load_predictor` is loaded once per worker and kept there. Each worker limits torch
to its share of the cores, `worker_threads(cores, workers)`.

On a cluster, what the workers read by path (the dataroot, SIMEVAL_HOME with its checkpoints and embedded
dataset, --checkpoint, --trajectory-set, --video) must be the same path on every node (a shared file system);
results are written by the driver only. Every actor checks that its node runs the same versions of simeval's
packages as the driver (`package_versions`) and refuses to start otherwise.
"""
from __future__ import annotations

import os
import socket
import sys
import threading
import time
import traceback
from abc import ABC, abstractmethod
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from simeval.app.interrupts import KILL_GRACE_S, children, kill_children, stop_processes
from simeval.errors import UserError
from simeval.signals import interrupts_deferred, raise_if_interrupted

BACKENDS = ("local", "processes", "ray")
DEFAULT_BACKEND = "processes"
# where tasks are Scenes with their maps, pickling them to worker processes costs more than the workers gain on
# 2 cores (`python benchmarks/scale.py`: open-loop text prediction in 2 processes 0.59x of in-process): those
# commands (open-loop prediction, feature extraction) default to the local backend
IN_PROCESS_BACKEND = "local"
MAX_DEFAULT_WORKERS = 4
DEFAULT_WORKERS = max(1, min(MAX_DEFAULT_WORKERS, os.cpu_count() or 1))  # the CPU cores, at most 4
ATTEMPTS = 2  # a failing task is run once more before it is recorded as failed
# [s] what starting a pool of 2 workers costs before their first item runs (the forkserver importing the harness,
# torch and highway-env, then forking and binding each worker) on an otherwise idle 2-core machine (docs/results.md,
# "Closed-loop harness speed"); what each worker then loads once (a predictor, a dataset: `worker_setup`) is added
# to it as this process measured it
POOL_START_S = 6.0
# [fraction] of its own pace this process keeps while the workers start: on 2 cores the start's processes (the
# forkserver's imports, then each worker's fork, bind and loads) hold about a core of the two
CALLER_PACE_WHILE_STARTING = 0.5
# the packages whose versions must match between the driver and every Ray node
PINNED_PACKAGES = ("simeval", "torch", "numpy", "nuscenes-devkit", "highway-env", "gymnasium", "transformers", "ray")
# the environment a Ray worker needs from the driver's (offline hub, headless rendering, the cache folder)
FORWARDED_ENV = ("SIMEVAL_HOME", "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "SDL_VIDEODRIVER", "PYTHONPATH")
RAY_CONNECT_TIMEOUT_S = 5.0  # [s] an address that does not answer within this is unreachable


@dataclass(frozen=True)
class TaskFailed:
    """What `Executor.map` yields for an item whose task failed on every attempt; error: "Type: message"."""

    error: str


def workers_pay_off(items_left: int, item_cpu_s: float, item_wall_s: float, workers: int, start_s: float) -> bool:
    """Whether `workers` processes, started now in the background and ready after `start_s` [s], would finish
    `items_left` items sooner than this process alone, whose items took `item_cpu_s` of CPU time (all its threads)
    and `item_wall_s` of wall time each so far.

    This process alone takes L * w, w = min(item_cpu_s, item_wall_s): the CPU time where the item is one thread's
    (on a busy machine the items and the start stretch alike, and the choice stays one of the work's size), the
    wall time where it runs on several (torch's threads). A worker runs on its share of the cores (one of two), so
    it takes an item in about item_cpu_s: `workers` of them take one every r * w, r = item_cpu_s / (workers * w).
    While they start, this process runs on at CALLER_PACE_WHILE_STARTING (f) of its pace and nothing waits for
    them; then they take what is left: start_s + (L * w - f * start_s) * r < L * w, i.e.
    L * w * (1 - r) > start_s * (1 - f * r). Items that keep every core busy here (r >= 1) gain nothing."""
    if workers <= 1 or item_cpu_s <= 0.0:
        return False
    item_s = min(item_cpu_s, item_wall_s) if item_wall_s > 0.0 else item_cpu_s
    ratio = item_cpu_s / (workers * item_s)
    if ratio >= 1.0:
        return False
    return items_left * item_s * (1.0 - ratio) > start_s * (1.0 - CALLER_PACE_WHILE_STARTING * ratio)


_SETUP_LOCK = threading.Lock()
# [s] this process's `worker_setup` time: CPU and wall time of those done, how many run now (on any thread), and
# since when (CPU, wall) one has run without a break: setups that overlap count once
_SETUP: dict[str, Any] = {"cpu_s": 0.0, "wall_s": 0.0, "running": 0, "since": (0.0, 0.0)}
_SETUP_DEPTH = threading.local()  # a setup within a setup (a joint model loading its parts) is counted once


@contextmanager
def worker_setup() -> Iterator[None]:
    """Marks work this process does once and keeps (a predictor's or a dataset's load, cached per process) that
    each worker process would do once too: its time is a cost of starting workers, not of the items that ran
    first here (`ProcessExecutor` adds this process's setups so far to POOL_START_S and leaves them out of the
    items' pace, the one running now included). Training a missing checkpoint is not one: the workers find it
    trained."""
    depth = getattr(_SETUP_DEPTH, "n", 0)
    _SETUP_DEPTH.n = depth + 1
    if depth == 0:
        with _SETUP_LOCK:
            if not _SETUP["running"]:
                _SETUP["since"] = (time.process_time(), time.perf_counter())
            _SETUP["running"] += 1
    try:
        yield
    finally:
        _SETUP_DEPTH.n = depth
        if depth == 0:
            with _SETUP_LOCK:
                if _SETUP["running"] == 1:  # the last one running ends: its stretch is done
                    cpu_s, wall_s = _setup_running_s()
                    _SETUP["cpu_s"] += cpu_s
                    _SETUP["wall_s"] += wall_s
                _SETUP["running"] -= 1


def _setup_running_s() -> tuple[float, float]:
    """(CPU, wall) seconds since the setups running now began (0, 0 when none runs); the caller holds the lock."""
    if not _SETUP["running"]:
        return 0.0, 0.0
    cpu0, wall0 = _SETUP["since"]
    return time.process_time() - cpu0, time.perf_counter() - wall0


def setup_seconds() -> tuple[float, float]:
    """(CPU, wall) seconds of this process's `worker_setup`s so far, the one running now included."""
    with _SETUP_LOCK:
        cpu_s, wall_s = _setup_running_s()
        return _SETUP["cpu_s"] + cpu_s, _SETUP["wall_s"] + wall_s


def worker_threads(cores: int, workers: int) -> int:
    """Torch threads of each of `workers` workers sharing `cores` CPU cores (at least one)."""
    return max(1, cores // max(1, workers))


def package_versions() -> dict[str, str | None]:
    """The installed versions of PINNED_PACKAGES (None: not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for name in PINNED_PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[-1] if text else ''}".rstrip(": ")


class Executor(ABC):
    """Maps a function over items on `workers` workers of one backend; a context manager that frees them."""

    backend: str
    workers: int

    @abstractmethod
    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        """fn(item) for every item, yielded in item order (a `TaskFailed` where it failed twice). `fn` must be
        picklable for the processes and ray backends (a module-level function or a picklable object)."""

    def map_or_raise(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        """`map` for work that cannot go on without every result (features, dataset logs): the results in item
        order; RuntimeError naming the first item that failed twice."""
        for i, result in enumerate(self.map(fn, items)):
            if isinstance(result, TaskFailed):
                raise RuntimeError(f"task {i + 1} of {len(items)} failed twice on the {self.backend} backend: {result.error}")
            yield result

    def close(self) -> None:
        """Stop the workers (nothing to do for a backend without any)."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalExecutor(Executor):
    """Runs every task in this process, one after another (torch keeps every core)."""

    backend = "local"
    workers = 1

    def map(self, fn, items):
        for item in items:
            raise_if_interrupted()
            yield _attempt(fn, item)


def _attempt(fn, item):
    """fn(item), run once more when it raises; a TaskFailed when it raised both times."""
    for attempt in range(ATTEMPTS):
        try:
            return fn(item)
        except UserError:
            raise  # a mistake in the input fails the same way again: said at once, not retried
        except Exception as exc:  # noqa: BLE001 -- a failed task is recorded, the run goes on
            if attempt == ATTEMPTS - 1:
                return TaskFailed(_describe(exc))
    raise AssertionError("unreachable")


class _Scheduler:
    """Keeps every worker busy with one task, retries failures once and yields results in item order.

    A backend supplies `submit(index) -> handle` (on an idle worker), `wait(handles) -> finished handles` and
    `outcome(handle) -> (ok, result or error text)`, which frees the handle's worker (or replaces it, when it died).
    """

    def __init__(self, n_items: int, slots: int) -> None:
        self.n = n_items
        self.slots = slots

    def run(self, submit, wait, outcome) -> Iterator[Any]:
        """The results in item order."""
        results: dict[int, Any] = {}
        attempts = [0] * self.n
        queue = list(range(self.n))
        queue.reverse()  # pop() takes the next item in order
        running: dict[Any, int] = {}
        emitted = 0
        while emitted < self.n:
            while queue and len(running) < self.slots:
                i = queue.pop()
                running[submit(i)] = i
            if running:
                for handle in wait(list(running)):
                    i = running.pop(handle)
                    ok, value = outcome(handle)
                    if ok:
                        results[i] = value
                    else:
                        attempts[i] += 1
                        if attempts[i] >= ATTEMPTS:
                            results[i] = TaskFailed(value)
                        else:
                            queue.append(i)  # next to run
            while emitted in results:
                yield results.pop(emitted)
                emitted += 1


# ------------------------------------------------------------------------------------------- processes

_BOUND: dict[str, Any] = {}  # the function a worker process was started with


def _bind_worker(fn, threads: int) -> None:
    import signal

    import torch

    # Ctrl-C reaches the whole process group: the driver stops the workers, which need not print tracebacks of it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    _BOUND["fn"] = fn


def _call_bound(item):
    return _BOUND["fn"](item)


def _stop_pools(pools) -> None:
    """Terminate the process pools' workers now (killed when they have not exited within KILL_GRACE_S), then the
    forkserver with any child it still has, then the resource tracker.

    ProcessPoolExecutor.shutdown would wait for the running tasks; an interrupted run must end at once and leave
    no child process. The forkserver and resource tracker would outlive the workers otherwise, and a forkserver
    child that no pool knows of (one whose start was cut short) keeps the forkserver, and so its `_stop`, waiting.
    """
    import psutil
    from multiprocessing import forkserver, resource_tracker

    with interrupts_deferred():  # a second Ctrl-C must not cut the clean-up short
        processes = [p for pool in pools for p in (getattr(pool, "_processes", None) or {}).values()]
        for pool in pools:
            pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        deadline = time.monotonic() + KILL_GRACE_S
        for process in processes:
            process.join(timeout=max(0.0, deadline - time.monotonic()))
        for process in processes:
            if process.is_alive():
                process.kill()
                process.join(timeout=KILL_GRACE_S)
        server = forkserver._forkserver
        if server._forkserver_pid is not None:
            kill_children(server._forkserver_pid)
            try:  # the server ends when the last holder of its "alive" pipe (this process, its children) is gone
                psutil.Process(server._forkserver_pid).terminate()
            except psutil.Error:
                pass
            server._stop()
        resource_tracker._resource_tracker._stop()


# what a worker process imports once, in the forkserver it forks from
PRELOAD = ["simeval.app.episodes", "simeval.app.replay", "scenarios.highway", "highway_env", "nuscenes", "torch"]
WATCH_S = 0.1  # [s] how often the pool's thread looks at the caller's pace (and a stop, at the thread)


def _ready() -> bool:
    """The probe a worker answers once it has started (forked, bound): from then on it takes items at once."""
    return True


def _end_forkserver() -> None:
    """Kill the forkserver's children and terminate it: a worker's start waiting on it then fails at once."""
    import psutil
    from multiprocessing import forkserver

    pid = forkserver._forkserver._forkserver_pid
    if pid is None:
        return
    kill_children(pid)
    try:  # the server ends when the last holder of its "alive" pipe (this process, its children) is gone
        psutil.Process(pid).terminate()
    except psutil.Error:
        pass


class _PoolStart:
    """The workers of one `map`, started by a thread of their own while the caller runs items itself.

    The caller claims items in order (`claim`). The thread watches its pace: once the items not yet begun, at the
    CPU and wall time per item begun so far (the first one's while it runs; the `worker_setup`s meanwhile left
    out), would keep the caller busy longer than the workers take to start and run them (`workers_pay_off`), it
    starts the pool, with SIGINT blocked (the forkserver and its workers
    inherit the mask: a Ctrl-C to the process group while the forkserver imports is this process's alone). It
    creates `workers` pools of one process each (the first waits seconds for the forkserver's imports), waits until
    every worker has answered a probe, then, holding the lock the claims take, hands the items not yet claimed to
    the workers (`handover`) and gives each ready worker its first one at once, while the caller may still be
    running its last. A start that fails (no worker answers: a function that does not pickle, workers dying as
    they bind) leaves every item to the caller. `stop` ends a start under way: the forkserver is ended until the
    thread gives up (a process whose start is cut short is the forkserver's child, killed with it), then every
    pool's process is stopped.

    pool_start_s: the pool's start [s]; with_setups: this process's `worker_setup`s so far are added to it (each
    worker repeats them).
    """

    def __init__(self, fn: Callable[[Any], Any], items: Sequence[Any], workers: int, pool_start_s: float,
                 with_setups: bool = False) -> None:
        import multiprocessing as mp

        self.fn, self.items, self.workers, self.pool_start_s = fn, items, workers, pool_start_s
        self.with_setups = with_setups
        self.ctx = mp.get_context("forkserver")
        self.lock = threading.Lock()  # guards everything below between the caller and the thread
        self.claimed = 0  # items [0, claimed) are the caller's
        self.handover: int | None = None  # items [handover, n) are the workers' (None: not handed over)
        self.stopped = False
        self.starting = False  # the thread has begun to start the pool
        self.error: str | None = None  # why the start failed (None: it has not)
        self.settled = threading.Event()  # the workers are ready, or the start failed
        self.woken = threading.Event()  # the watch is to end now
        self.pools: list[Any] = []  # every pool of this map, the replacements of workers that died included
        self.idle: list[Any] = []  # ready pools without an item
        self.owner: dict[Any, Any] = {}  # future -> its pool
        self.first: dict[int, Any] = {}  # item index -> the future the thread gave it at the handover
        self.thread = threading.Thread(target=self._run, daemon=True, name="simeval-pool-start")

    def claim(self) -> int | None:
        """The next item for the caller to run, or None: every item is claimed, or the workers took the rest."""
        with self.lock:
            if self.handover is not None or self.claimed >= len(self.items):
                return None
            self.claimed += 1
            return self.claimed - 1

    def begin(self) -> None:
        self.cpu0 = time.process_time()  # this process's CPU time, all its threads: what the workers would share
        self.wall0 = time.perf_counter()
        self.setup0 = setup_seconds()
        self.thread.start()

    def new_pool(self):
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=1, mp_context=self.ctx, initializer=_bind_worker,
                                   initargs=(self.fn, worker_threads(os.cpu_count() or 1, self.workers)))
        self.pools.append(pool)
        return pool

    def _worth_starting(self) -> bool | None:
        """Whether to start the pool now (None: never, the caller has begun every item or the map is stopped)."""
        n = len(self.items)
        with self.lock:
            if self.stopped or self.claimed >= n:
                return None
            begun = self.claimed
        if self.pool_start_s <= 0:
            return True
        if not begun:
            return False
        workers = min(self.workers, n - begun)
        setup_cpu, setup_wall = setup_seconds()
        item_cpu = (time.process_time() - self.cpu0 - (setup_cpu - self.setup0[0])) / begun
        item_wall = (time.perf_counter() - self.wall0 - (setup_wall - self.setup0[1])) / begun
        start_s = self.pool_start_s + (setup_cpu if self.with_setups else 0.0)  # a worker's loads: one core each
        if not workers_pay_off(n - begun, item_cpu, item_wall, workers, start_s):
            return False
        self.workers = workers
        return True

    def _run(self) -> None:
        import signal
        from concurrent.futures import wait as wait_futures
        from multiprocessing import forkserver, resource_tracker

        while not (worth := self._worth_starting()):
            if worth is None or self.woken.wait(WATCH_S):
                return
        self.ctx.set_forkserver_preload(PRELOAD)
        with self.lock:
            if self.stopped:
                return
            self.starting = True  # from here a stop ends the forkserver
        try:
            resource_tracker.ensure_running()  # its start unblocks SIGINT in this thread: first, then the block
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})  # this thread's; the forkserver inherits it
            forkserver.ensure_running()
        except Exception as exc:  # noqa: BLE001 -- a start that fails leaves the items to the caller
            with self.lock:
                self.error = _describe(exc)
            self.settled.set()
            return
        probes: dict[Any, Any] = {}
        error = None
        try:
            for _ in range(self.workers):
                with self.lock:
                    if self.stopped:
                        return
                    pool = self.new_pool()
                probes[pool.submit(_ready)] = pool  # starts its process (outside the lock: it waits on the forkserver)
            wait_futures(list(probes))
        except BaseException as exc:  # noqa: BLE001 -- a start that fails leaves the items to the caller
            error = _describe(exc)
        with self.lock:
            if self.stopped:
                return
            ready = [pool for probe, pool in probes.items()
                     if error is None and not probe.cancelled() and probe.exception() is None]
            if not ready:
                failed = [probe.exception() for probe in probes if probe.done() and not probe.cancelled()]
                self.error = error or (_describe(next(e for e in failed if e)) if any(failed) else "no worker started")
            else:
                self.handover = self.claimed
                self.idle = ready
                for i in range(self.handover, min(len(self.items), self.handover + len(ready))):
                    self.first[i] = self.submit(i)
        self.settled.set()

    def submit(self, i: int):
        """items[i] on an idle ready worker (the one the handover gave it, for a worker's first item)."""
        if i in self.first:
            return self.first.pop(i)
        pool = self.idle.pop()
        future = pool.submit(_call_bound, self.items[i])
        self.owner[future] = pool
        return future

    def run_handed_over(self) -> Iterator[Any]:
        """The results of items [handover, n) on the ready workers, in item order."""
        from concurrent.futures import FIRST_COMPLETED
        from concurrent.futures import wait as wait_futures
        from concurrent.futures.process import BrokenProcessPool

        start = self.handover

        def submit(i):
            with interrupts_deferred():  # a replacement's submit starts its process
                return self.submit(start + i)

        def wait(handles):
            return wait_futures(handles, return_when=FIRST_COMPLETED).done

        def outcome(future):
            pool = self.owner.pop(future)
            exc = future.exception()
            if isinstance(exc, BrokenProcessPool):  # the worker died: a fresh one takes its place
                with interrupts_deferred():
                    pool.shutdown(wait=False, cancel_futures=True)
                    self.pools.remove(pool)
                    self.idle.append(self.new_pool())
                return False, "WorkerDied: the worker process running it exited"
            self.idle.append(pool)
            if exc is None:
                return True, future.result()
            if isinstance(exc, UserError):
                raise exc
            return False, _describe(exc)

        slots = len(self.idle) + len(self.first)
        yield from _Scheduler(len(self.items) - start, slots).run(submit, wait, outcome)

    def wait_settled(self) -> None:
        while not self.settled.wait(WATCH_S):  # a timed wait: a signal's handler runs meanwhile
            if not self.thread.is_alive():
                break

    def shutdown(self) -> None:
        """Let the started workers exit (they have no item left)."""
        with interrupts_deferred():
            for pool in self.pools:
                pool.shutdown()
            self.pools.clear()

    def stop(self) -> None:
        """Stop every worker of this map now, a start under way included (see the class)."""
        with interrupts_deferred():  # a second Ctrl-C must not cut the stop short
            with self.lock:
                self.stopped = True
                starting = self.starting
            self.woken.set()
            deadline = time.monotonic() + KILL_GRACE_S
            while self.thread.is_alive() and time.monotonic() < deadline:
                if starting:
                    _end_forkserver()
                self.thread.join(timeout=WATCH_S)
            if starting:
                _stop_pools(self.pools)
            self.pools.clear()


class ProcessExecutor(Executor):
    """Worker processes on this machine, started per `map` from a forkserver (one clean process that imported the
    harness once: a plain fork of a parent whose torch thread pool runs can deadlock, spawn would re-import
    everything per worker). Each worker is a pool of one process, so a worker that dies takes only its own task
    down. An interrupted `map`, or `close` while one runs, stops every worker, those still starting included.

    The default backend never loses to one process: `map` runs the items in this process, one after another, and
    a thread watches its pace (`_PoolStart`): once the items not yet begun, at its pace per item so far (the
    first one's while it runs, its loads left out), would keep this process busy longer than the workers take to
    start (`pool_start_s` and the loads each repeats, `worker_setup`) and then run them (`workers_pay_off`), the
    workers start in the background while this process runs on.
    When every worker is ready, the workers take the items not yet begun here (each its first at once) and this
    process waits for their results. Until then nothing waits for the workers: a few cheap items (2 cv episodes,
    a short test, short episodes of a learned predictor that each worker would load first, items that already
    use every core here) never start a process, and items that run out before the workers are ready cost only the
    start's CPU, then the workers still starting are stopped. A start that fails leaves the items to this process
    (said on stderr). One worker, or a single item, runs in this process. This process is not one more worker
    beside them: the workers hold the cores' torch threads between them (`worker_threads`).

    pool_start_s: [s] the start weighed against the work (None: POOL_START_S plus this process's `worker_setup`s
    so far; a number is the whole start); 0 starts the workers at once and waits for them (this process runs an
    item only when the start fails).
    """

    backend = "processes"

    def __init__(self, workers: int, pool_start_s: float | None = None) -> None:
        self.workers = workers
        self.pool_start_s = pool_start_s
        self._running: list[_PoolStart] = []  # the workers of each map that runs now

    def map(self, fn, items):
        pool_start_s = POOL_START_S if self.pool_start_s is None else self.pool_start_s
        n = len(items)
        if self.workers <= 1 or n <= 1:
            yield from LocalExecutor().map(fn, items)
            return
        start = _PoolStart(fn, items, min(self.workers, n), pool_start_s, with_setups=self.pool_start_s is None)
        self._running.append(start)
        try:
            start.begin()
            if pool_start_s <= 0:
                start.wait_settled()
            while (i := start.claim()) is not None:
                raise_if_interrupted()
                yield _attempt(fn, items[i])
            if start.handover is None:  # every item ran here: workers still starting are stopped
                if start.error is not None:
                    print(f"simeval: the worker processes did not start ({start.error}); the items ran in this "
                          "process", file=sys.stderr)
                start.stop()
                return
            yield from start.run_handed_over()
            start.shutdown()
        except BaseException:  # interrupted (SIGINT / SIGTERM), failed or closed early: leave no process behind
            start.stop()
            raise
        finally:
            self._running.remove(start)

    def close(self) -> None:
        for start in list(self._running):
            start.stop()


# ------------------------------------------------------------------------------------------- ray

def _ray_actor_class():
    import ray

    @ray.remote
    class Worker:
        """One Ray worker: binds a function once, then runs it on the items it is fed."""

        def __init__(self, threads: int, versions: dict[str, str | None]) -> None:
            import torch

            here = package_versions()
            differ = {k: (v, here.get(k)) for k, v in versions.items() if here.get(k) != v}
            self.refusal = (f"node {socket.gethostname()} runs other package versions than the driver: "
                            + ", ".join(f"{k} {h} (driver {d})" for k, (d, h) in differ.items())) if differ else None
            torch.set_num_threads(threads)
            self.fn = None
            self.bound = None

        def ready(self) -> str | None:
            return self.refusal

        def bind(self, key: int, fn) -> None:
            self.fn, self.bound = fn, key

        def run(self, key: int, item):
            if self.bound != key:
                raise RuntimeError("the worker was not bound to this map's function")
            try:
                return True, self.fn(item)
            except UserError as exc:
                return None, str(exc)  # the driver raises it: not retried
            except Exception as exc:  # noqa: BLE001 -- reported to the driver, which retries once
                traceback.print_exc()
                return False, _describe(exc)

    return Worker


def _reachable(address: str) -> bool:
    """Whether HOST:PORT (of `ray://HOST:PORT` or `HOST:PORT`) accepts a TCP connection and speaks gRPC (as Ray's GCS
    and Ray Client server do) within RAY_CONNECT_TIMEOUT_S. Ray itself would retry a port that is open but no Ray's
    for minutes, printing a warning each time."""
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        return False
    try:
        with socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError:
        return False
    try:
        import grpc  # ray[client]
    except ImportError:
        return True  # cannot tell: ray.init will
    channel = grpc.insecure_channel(hostport)
    try:
        grpc.channel_ready_future(channel).result(timeout=RAY_CONNECT_TIMEOUT_S)
        return True
    except grpc.FutureTimeoutError:
        return False
    finally:
        channel.close()


@contextmanager
def _ray_keeps_signal_handlers() -> Iterator[None]:
    """ray.init sets SIGTERM handlers of its own: in Python (sys.exit: exit 15, or 1 after a drain), which it may not
    while this runs, and in C++ (abseil's failure-signal handler: a stack dump, then an abort 3 s later), which the
    Python handler, set again at the end, replaces. An interrupted start is shut down by connect_ray."""
    import signal

    import ray._private.utils as ray_utils

    original = getattr(ray_utils, "set_sigterm_handler", None)
    if original is not None:
        ray_utils.set_sigterm_handler = lambda handler: None
    try:
        yield
    finally:
        if original is not None:
            ray_utils.set_sigterm_handler = original
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, signal.getsignal(signal.SIGTERM))


def running_cluster() -> str | None:
    """The address of the Ray cluster that this machine's `ray start` (or RAY_ADDRESS) names, when it answers;
    None when there is none, or its record is stale (/tmp/ray/ray_current_cluster of a cluster that was killed)."""
    from ray._private.services import get_ray_address_from_environment

    try:
        address = get_ray_address_from_environment(None, None)
    except Exception:  # noqa: BLE001 -- an unreadable record is no cluster
        return None
    return address if address and address not in ("auto", "local") and _reachable(address) else None


def stop_local_cluster(existing: set[int]) -> None:
    """ray.shutdown() of the cluster this process started, then stop what is left of the processes it started
    (those of this process's descendants not in `existing`): Ray's agents outlive the raylet they belong to."""
    import ray

    with interrupts_deferred():  # a second Ctrl-C must not leave the local cluster running
        started = [p for p in children() if p.pid not in existing]
        ray.shutdown()
        stop_processes(started)


def connect_ray(address: str | None) -> bool:
    """Connect this process to Ray; returns whether it started (and must stop) the cluster.

    address None: the cluster this process already joined, else the one running on this machine (`ray start`;
    joined, and said so on stderr), else a new local one on this machine's cores; "auto": the cluster `ray start`
    runs on this machine; `ray://HOST:PORT` (Ray Client) or `HOST:PORT` (GCS). UserError (one line) when the
    address cannot be reached.
    """
    import ray

    if address not in (None, "auto") and not _reachable(address):
        raise UserError(f"--ray-address {address}: no Ray cluster answers there (start one with `ray start --head`, "
                        "or leave --ray-address out to start a local one)")
    if ray.is_initialized():
        return False
    if address is None and os.environ.get("RAY_ADDRESS"):
        address = os.environ["RAY_ADDRESS"]
        if not _reachable(address):
            raise UserError(f"RAY_ADDRESS={address}: no Ray cluster answers there (unset it to start a local one)")
    env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
    from simeval.paths import cache_dir

    env["SIMEVAL_HOME"] = str(cache_dir())  # the same checkpoints and embedded dataset on every node (shared path)
    runtime_env = {"env_vars": env}
    if address is None:
        existing = {p.pid for p in children()}
        address = running_cluster()
        if address is None:
            try:
                with _ray_keeps_signal_handlers():  # "local": a new cluster, whatever a stale record names
                    ray.init(address="local", num_cpus=os.cpu_count() or 1, include_dashboard=False,
                             log_to_driver=False, runtime_env=runtime_env, configure_logging=False)
            except BaseException:  # interrupted while starting (seconds, on a busy machine): what started goes
                stop_local_cluster(existing)
                raise
            return True
        print(f"simeval: --backend ray: joining the Ray cluster already running at {address} "
              "(--ray-address chooses another)", file=sys.stderr)
    try:
        with _ray_keeps_signal_handlers():
            ray.init(address=address, log_to_driver=False, runtime_env=runtime_env, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise UserError(f"--ray-address {address}: cannot connect to a Ray cluster ({str(exc).splitlines()[0]})") from exc
    return False


class RayExecutor(Executor):
    """Ray actors, one per worker, each holding `cores // workers` of the cluster's CPUs; kept for the executor's
    life, so a predictor is loaded once per actor for every `map` of a run."""

    backend = "ray"

    def __init__(self, workers: int, address: str | None = None) -> None:
        import ray

        self.started, self.actors, self._maps = False, [], 0
        self._existing = {p.pid for p in children()}  # the processes that are not the local cluster's
        try:
            self.started = connect_ray(address)
            cpus = int(ray.cluster_resources().get("CPU", 1))
            if workers > cpus:
                print(f"simeval: --workers {workers}: the Ray cluster has {cpus} CPU(s); running {cpus} workers", file=sys.stderr)
            self.workers = max(1, min(workers, cpus))
            self.threads = worker_threads(cpus, self.workers)
            self._actor_class = _ray_actor_class()
            self._versions = package_versions()
            self.actors = [self._new_actor() for _ in range(self.workers)]
            refusals = [r for r in ray.get([a.ready.remote() for a in self.actors]) if r]
        except BaseException:  # interrupted or refused while starting: the actors and a cluster started go
            self.close()
            raise
        if refusals:
            self.close()
            raise UserError(refusals[0] + "; install the same versions on every node")

    def _new_actor(self):
        return self._actor_class.options(num_cpus=self.threads).remote(self.threads, self._versions)

    def map(self, fn, items):
        import ray
        from ray.exceptions import RayActorError, RayError

        if not items:
            return
        self._maps += 1
        key = self._maps
        fn_ref = ray.put(fn)  # shipped once through the object store, bound once per actor
        ray.get([a.bind.remote(key, fn_ref) for a in self.actors])
        idle = list(self.actors)
        owner: dict[Any, Any] = {}

        def submit(i):
            actor = idle.pop()
            ref = actor.run.remote(key, items[i])
            owner[ref] = actor
            return ref

        def wait(handles):
            done, _ = ray.wait(handles, num_returns=1)
            return done

        def outcome(ref):
            actor = owner.pop(ref)
            try:
                ok, value = ray.get(ref)
            except RayActorError as exc:  # the actor's process or node died: a fresh actor takes its place
                self.actors.remove(actor)
                actor = self._new_actor()
                ray.get(actor.bind.remote(key, fn_ref))
                self.actors.append(actor)
                ok, value = False, f"WorkerDied: {_describe(exc)}"
            except RayError as exc:  # the task could not run (an item or result that does not (un)pickle)
                ok, value = False, _describe(exc)
            idle.append(actor)
            if ok is None:
                raise UserError(value)
            return ok, value

        yield from _Scheduler(len(items), len(self.actors)).run(submit, wait, outcome)

    def close(self) -> None:
        import ray

        with interrupts_deferred():  # a second Ctrl-C must not leave the local cluster running
            for actor in self.actors:
                ray.kill(actor)
            self.actors = []
            if self.started:
                stop_local_cluster(self._existing)
                self.started = False


def make_executor(backend: str = DEFAULT_BACKEND, workers: int = DEFAULT_WORKERS, ray_address: str | None = None) -> Executor:
    """The executor of `--backend`, `--workers`, `--ray-address` (UserError for a bad combination)."""
    if backend not in BACKENDS:
        raise UserError(f"--backend {backend}: expected one of {', '.join(BACKENDS)}")
    if ray_address is not None and backend != "ray":
        raise UserError(f"--ray-address is for --backend ray (got --backend {backend})")
    if backend == "local":
        return LocalExecutor()
    if backend == "processes":
        return ProcessExecutor(workers)
    return RayExecutor(workers, ray_address)


def executor_from_args(args) -> Executor:
    """`make_executor` of a command's parsed --backend / --workers / --ray-address."""
    return make_executor(getattr(args, "backend", DEFAULT_BACKEND), getattr(args, "workers", DEFAULT_WORKERS),
                         getattr(args, "ray_address", None))
