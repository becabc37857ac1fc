"""SIGTERM and SIGINT at any moment of a run with workers end it within 10 s with exit 130, leaving no process.

Each case starts a real `python -m simeval highway --model cv --workers 2` in a session of its own, waits for a
moment of the run as seen from outside (its SIGTERM handler installed, the forkserver started, the first episode
written), sends the signal (to the command, or to its whole process group as Ctrl-C does) and checks the exit code,
the time to it, and that no process of the session, nor any that the run had started, is left.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import psutil
import pytest

STOP_WITHIN_S = 10.0  # [s] the promise (README "Failure behaviour")
MOMENT_WITHIN_S = 120.0  # [s] for the moment to come on a loaded machine; not what is tested
EPISODES = 40  # enough for the processes backend to start its workers after the first (never all run)


def _catches_sigterm(pid: int) -> bool:
    """Whether the process has a handler for SIGTERM (its SigCgt mask in /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


def _session(sid: int) -> list[psutil.Process]:
    """The live (not zombie) processes of session `sid`."""
    out = []
    for proc in psutil.process_iter():
        try:
            if os.getsid(proc.pid) == sid and proc.status() != psutil.STATUS_ZOMBIE:
                out.append(proc)
        except (OSError, psutil.Error):
            continue
    return out


def _started(sid: int, marker: str) -> bool:
    for proc in _session(sid):
        try:
            if marker in " ".join(proc.cmdline()):
                return True
        except psutil.Error:
            continue
    return False


def _written(out: Path) -> bool:
    rows = out / "episodes.jsonl"
    return rows.is_file() and rows.read_bytes().count(b"\n") >= 1


MOMENTS: dict[str, Callable[[subprocess.Popen, Path], bool]] = {
    # while the command tree is still being imported
    "handler installed": lambda p, out: _catches_sigterm(p.pid),
    # the forkserver preloads the harness while the first worker waits to be forked (the hang of issue 22) and the
    # caller runs episodes: the pool starts in the background
    "forkserver started": lambda p, out: _started(p.pid, "multiprocessing.forkserver"),
    "first episode written": lambda p, out: _written(out),
    "ray cluster started": lambda p, out: _started(p.pid, "raylet"),
}


@pytest.mark.parametrize("moment, delay_s, signum, to_group, backend", [
    ("handler installed", 0.0, signal.SIGTERM, False, "processes"),
    ("forkserver started", 0.0, signal.SIGTERM, False, "processes"),
    # the pool starts in the background while the caller runs episodes: Ctrl-C reaches the importing forkserver too
    ("forkserver started", 0.0, signal.SIGINT, True, "processes"),
    ("first episode written", 0.0, signal.SIGINT, True, "processes"),  # Ctrl-C reaches the whole group
    ("ray cluster started", 0.0, signal.SIGTERM, False, "ray"),
    ("first episode written", 0.0, signal.SIGTERM, False, "ray"),
])
def test_a_signal_at_any_moment_ends_the_run_with_130_within_10_s_and_no_process_left(moment, delay_s, signum,
                                                                                       to_group, backend, tmp_path):
    out = tmp_path / "run"
    command = [sys.executable, "-m", "simeval", "highway", "--model", "cv", "--episodes", str(EPISODES),
               "--workers", "2", "--backend", backend, "--out", str(out)]
    stderr = tmp_path / "stderr"
    run = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL, stderr=stderr.open("w"))
    try:
        deadline = time.monotonic() + MOMENT_WITHIN_S
        while not MOMENTS[moment](run, out):
            assert run.poll() is None, f"the run ended ({run.returncode}) before {moment}: {stderr.read_text()}"
            assert time.monotonic() < deadline, f"{moment} did not come within {MOMENT_WITHIN_S} s"
            time.sleep(0.01)
        time.sleep(delay_s)
        started = {proc for proc in psutil.Process(run.pid).children(recursive=True)}
        if to_group:
            os.killpg(run.pid, signum)
        else:
            run.send_signal(signum)
        sent = time.monotonic()
        try:
            rc = run.wait(timeout=STOP_WITHIN_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running {STOP_WITHIN_S} s after {signal.Signals(signum).name} at {moment}")
        took = time.monotonic() - sent
        err = stderr.read_text()
        assert rc == 130, err
        assert "Traceback" not in err, err
        assert "interrupted" in err.splitlines()[-1], err
        time.sleep(0.5)  # what the command's exit orphaned is reaped by then
        left = [p for p in started if p.is_running() and p.status() != psutil.STATUS_ZOMBIE] + _session(run.pid)
        assert not left, [p.cmdline() for p in left]
        assert took < STOP_WITHIN_S
    finally:
        try:
            os.killpg(run.pid, signal.SIGKILL)  # a failed case leaves nothing behind either
        except ProcessLookupError:
            pass
        run.wait()


LOSES_ITS_INTERRUPT = '''
import os, signal
import numpy as np
from simeval.predictor import Prediction


class _Finalized:
    """Its finalizer is where the signal's handler runs: Python prints that KeyboardInterrupt as "ignored"."""

    def __del__(self):
        if os.environ.get("SIMEVAL_TEST_SIGNAL_ONCE") and not os.path.exists(os.environ["SIMEVAL_TEST_SIGNAL_ONCE"]):
            open(os.environ["SIMEVAL_TEST_SIGNAL_ONCE"], "w").close()
            os.kill(os.getpid(), signal.SIGINT)
            sum(range(1000))  # bytecode after the signal: the handler runs here, inside __del__


class Straight:
    def predict(self, scenes):
        _Finalized()  # gone at once: its __del__ runs inside predict
        t = np.arange(1, 13) / 2.0
        return [Prediction(np.stack([np.zeros(12), s.target.speed_mps * t], 1)[None], np.ones(1)) for s in scenes]


def make(**ignored):
    return Straight()
'''


def test_an_interrupt_raised_inside_a_finalizer_still_ends_the_run_at_once(tmp_path):
    """A signal whose KeyboardInterrupt is raised in a `__del__` is lost to Python ("Exception ignored"); the run
    raises it again at its next step (simeval.signals.raise_if_interrupted) and stops in an orderly way, naming
    --resume, instead of driving on until the hard deadline kills it."""
    (tmp_path / "lossy_models.py").write_text(LOSES_ITS_INTERRUPT)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}:{os.environ.get('PYTHONPATH', '')}",
           "SIMEVAL_TEST_SIGNAL_ONCE": str(tmp_path / "signalled")}
    out = tmp_path / "run"
    started = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "simeval", "highway", "--model", "lossy_models:make", "--episodes", "2",
                          "--backend", "local", "--out", str(out)], env=env, capture_output=True, text=True,
                         timeout=300)
    assert (tmp_path / "signalled").exists()  # the signal was sent from the finalizer
    assert run.returncode == 130, run.stderr[-2000:]
    last = run.stderr.strip().splitlines()[-1]
    assert "--resume" in last and "still stopping" not in last, run.stderr[-2000:]
    rows = (out / "episodes.jsonl").read_text().splitlines() if (out / "episodes.jsonl").exists() else []
    assert len(rows) < 2  # it stopped in the first episode, not after the run
    assert time.monotonic() - started < 300
