"""Interrupts: SIGINT and SIGTERM end a command at any moment as KeyboardInterrupt (exit 130), leaving no process.

`interrupts_raised()` turns both signals into KeyboardInterrupt for a command's life; the console command also arms
a hard deadline (`hard_exit_after_s`): if the orderly stop has not ended the process by then, its remaining child
processes are killed and it exits 130. `interrupts_deferred()` holds both signals during code that must not stop
half-way, such as starting or stopping a worker process: a forkserver child interrupted between its fork and the
parent's hand-over of its start data waits on that pipe forever, and the forkserver and the parent wait for it.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager
from typing import Any, Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)
INTERRUPTED_EXIT = 130  # 128 + SIGINT: what a shell reports for Ctrl-C
KILL_GRACE_S = 2.0  # [s] a child process asked to terminate is killed when it has not exited within this


class _State:
    raising = False  # interrupts_raised is active
    hard_exit_after_s: float | None = None
    watchdog: threading.Timer | None = None
    depth = 0  # nesting of interrupts_deferred
    held: list[int] = []  # signals received while deferred
    before_deferral: dict[int, Any] = {}


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def kill_children(pid: int | None = None, grace_s: float = KILL_GRACE_S) -> None:
    """Terminate every descendant process of `pid` (default: this one), kill those left after `grace_s`."""
    import psutil

    try:
        children = psutil.Process(pid or os.getpid()).children(recursive=True)
    except psutil.Error:
        return
    for child in children:
        try:
            child.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(children, timeout=grace_s)
    for child in alive:
        try:
            child.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(alive, timeout=grace_s)


def _hard_exit() -> None:
    try:
        print(f"simeval: still stopping {_State.hard_exit_after_s:g} s after the interrupt; killing its processes",
              file=sys.stderr, flush=True)
        kill_children(grace_s=0.5)
    finally:
        os._exit(INTERRUPTED_EXIT)


def _arm_watchdog() -> None:
    """Start the hard deadline at the first signal, raised or held (a held one may wait on a slow start-up)."""
    if _State.raising and _State.hard_exit_after_s is not None and _State.watchdog is None:
        _State.watchdog = threading.Timer(_State.hard_exit_after_s, _hard_exit)
        _State.watchdog.daemon = True
        _State.watchdog.start()


def _raise_interrupt(signum: int, frame: Any) -> None:
    _arm_watchdog()
    raise KeyboardInterrupt


@contextmanager
def interrupts_raised(hard_exit_after_s: float | None = None) -> Iterator[None]:
    """SIGINT and SIGTERM raise KeyboardInterrupt in the block (the handlers before it come back after it);
    hard_exit_after_s: after the first signal, kill the child processes and exit 130 once this has passed.
    Nested use keeps the outer one's handlers. Outside the main thread (where no handler can be set) it does nothing."""
    if _State.raising or not _in_main_thread():
        yield
        return
    previous = {s: signal.signal(s, _raise_interrupt) for s in SIGNALS}
    _State.raising, _State.hard_exit_after_s = True, hard_exit_after_s
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _State.raising, _State.hard_exit_after_s = False, None


def _hold(signum: int, frame: Any) -> None:
    _arm_watchdog()
    _State.held.append(signum)


def _deliver(signum: int, handler: Any) -> None:
    """Run the handler that a held signal would have met."""
    if callable(handler):
        handler(signum, None)
    elif handler == signal.SIG_DFL:
        os.kill(os.getpid(), signum)  # the handler is back: the default action (end the process) happens now
    # SIG_IGN (or None, a handler not set from Python): the signal was to be ignored


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM received in the block take effect at its end, through the handlers of before it (a
    KeyboardInterrupt at the block's end, for example). When the block raises, a held signal still takes effect
    unless the exception is already a KeyboardInterrupt. Outside the main thread it does nothing."""
    if not _in_main_thread():
        yield
        return
    if _State.depth == 0:
        _State.held = []
        _State.before_deferral = {s: signal.signal(s, _hold) for s in SIGNALS}
    _State.depth += 1
    interrupted = False
    try:
        yield
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        _State.depth -= 1
        if _State.depth == 0:
            previous, held = _State.before_deferral, _State.held
            for s, handler in previous.items():
                signal.signal(s, handler)
            _State.held, _State.before_deferral = [], {}
            if held and not interrupted:
                _deliver(held[0], previous[held[0]])

