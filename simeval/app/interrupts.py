"""Interrupts: SIGINT and SIGTERM end a command at any moment as KeyboardInterrupt (exit 130), leaving no process.

`interrupts_raised()` turns both signals into KeyboardInterrupt for a command's life; the console command also arms
a hard deadline (`hard_exit_after_s`): if the orderly stop has not ended the process by then, its remaining child
processes are killed and it exits 130. `simeval.signals.interrupts_deferred()` holds both signals during code that must not stop
half-way, such as starting or stopping a worker process: a worker whose start is cut short (the parent waiting
for its pid while the forkserver preloads) belongs to no pool, so nothing stops it; it waits for work forever,
holding the forkserver's "alive" pipe, and the parent's stop of the forkserver waits for both.
"""
from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
from contextlib import contextmanager
from typing import Any, Iterator

from simeval.app.outputs import interrupt_note
from simeval.signals import SIGNALS, clear_interrupt, note_interrupt

INTERRUPTED_EXIT = 130  # 128 + SIGINT: what a shell reports for Ctrl-C
KILL_GRACE_S = 2.0  # [s] a child process asked to terminate is killed when it has not exited within this


class _State:
    raising = False  # interrupts_raised is active


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def adopt_orphans() -> None:
    """Make this process the child subreaper of its descendants (Linux): one whose parent ends is re-parented to
    this process instead of init, so `kill_children` still finds it (Ray's agents outlive a killed raylet)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    PR_SET_CHILD_SUBREAPER = 36
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def children(pid: int | None = None) -> list[Any]:
    """The descendant processes (psutil.Process) of `pid` (default: this one), children's children included."""
    import psutil

    try:
        return psutil.Process(pid or os.getpid()).children(recursive=True)
    except psutil.Error:
        return []


def stop_processes(processes: list[Any], grace_s: float = KILL_GRACE_S) -> None:
    """Terminate the processes (psutil.Process), kill those left after `grace_s`."""
    import psutil

    for process in processes:
        try:
            process.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(processes, timeout=grace_s)
    for process in alive:
        try:
            process.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(alive, timeout=grace_s)


def kill_children(pid: int | None = None, grace_s: float = KILL_GRACE_S) -> None:
    """`stop_processes` of every descendant of `pid` (default: this one)."""
    stop_processes(children(pid), grace_s)


def _watchdog(wakeup: socket.socket, after_s: float) -> None:
    """From the first SIGINT / SIGTERM on, give the process `after_s` to end, then kill its children and end it.

    It hears the signal through the wakeup fd, which the interpreter writes when the signal arrives: a Python
    handler runs only when the main thread runs Python code, which a start-up in C (Ray's) may not for seconds.
    """
    numbers = {int(s) for s in SIGNALS}
    while True:
        try:
            received = wakeup.recv(64)
        except OSError:
            return
        if not received:  # closed: the command ended
            wakeup.close()
            return
        if numbers & set(received):
            break
    time.sleep(after_s)
    try:
        # what the orderly stop would have said: results are written as they go, so it holds here too
        print(f"simeval: interrupted; still stopping {after_s:g} s after the signal: its processes are killed; "
              f"{interrupt_note(resumable=False)}", file=sys.stderr, flush=True)
        devnull = os.open(os.devnull, os.O_WRONLY)
        for fd in (1, 2):  # what the main thread says of its children's deaths, in the moment left, is noise
            os.dup2(devnull, fd)
        for child in children():
            try:
                child.kill()
            except Exception:  # noqa: BLE001 -- gone already
                pass
    finally:
        os._exit(INTERRUPTED_EXIT)


def _raise_interrupt(signum: int, frame: Any) -> None:
    note_interrupt()  # should this KeyboardInterrupt be lost (raised in a finalizer), raise_if_interrupted raises it again
    raise KeyboardInterrupt


@contextmanager
def interrupts_raised(hard_exit_after_s: float | None = None) -> Iterator[None]:
    """SIGINT and SIGTERM raise KeyboardInterrupt in the block (the handlers before it come back after it);
    hard_exit_after_s: after the first signal, kill the child processes and exit 130 once this has passed.
    Nested use keeps the outer one's handlers. Outside the main thread (where no handler can be set) it does nothing."""
    if _State.raising or not _in_main_thread():
        yield
        return
    sockets, previous_wakeup = None, -1
    if hard_exit_after_s is not None:  # the watchdog first: a signal once the handlers are in finds it running
        sockets = socket.socketpair()
        sockets[1].setblocking(False)
        previous_wakeup = signal.set_wakeup_fd(sockets[1].fileno())
        threading.Thread(target=_watchdog, args=(sockets[0], hard_exit_after_s), daemon=True,
                         name="simeval-interrupt-watchdog").start()
    # then the handlers, last before the block: a signal the moment they are in (a run's start) is raised in the
    # block, not while the watchdog thread starts (KeyboardInterrupt out of this __enter__: a traceback, not 130)
    previous = {s: signal.signal(s, _raise_interrupt) for s in SIGNALS}
    _State.raising = True
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _State.raising = False
        clear_interrupt()
        if sockets is not None:
            signal.set_wakeup_fd(previous_wakeup)
            sockets[1].close()  # the watchdog, unless already counting down, ends
