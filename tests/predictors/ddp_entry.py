"""The processes of test_training_ddp.py: the `simeval` CLI (what `accelerate launch -m simeval` runs) with the
test's training profile installed, which a launched process cannot get by monkeypatching.

SIMEVAL_TEST_INTERRUPT_AT_EPOCH=N raises Ctrl-C in epoch N's selection loss (in every process, as test_training.py's
resume test does in one), then runs the same command again with --resume: an interrupted and resumed data-parallel
run in one launch (a second launch would double the test's time).
"""
from __future__ import annotations

import os
import shutil
import sys
from dataclasses import replace
from pathlib import Path


def profile():
    """The tiny test profile without dropout: each process draws dropout masks for its share of a batch, so only a
    deterministic forward pass makes the data-parallel run the single-process one's maths."""
    from conftest import tiny_training_profile

    prof = tiny_training_profile()
    return replace(prof, head=replace(prof.head, dropout=0.0))


def _interrupted(epoch: int):
    """A context in which `predictors.train.loop.evaluate_loss` raises Ctrl-C at its `epoch`-th call."""
    import contextlib

    import predictors.train.loop as T

    @contextlib.contextmanager
    def context():
        real, calls = T.evaluate_loss, {"n": 0}

        def evaluate_loss(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] == epoch:
                raise KeyboardInterrupt
            return real(*args, **kwargs)

        T.evaluate_loss = evaluate_loss
        try:
            yield
        finally:
            T.evaluate_loss = real

    return context()


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/, for conftest
    home = os.environ["SIMEVAL_HOME"]
    import conftest  # it points SIMEVAL_HOME at a fresh folder of its own: the calling test's is the one to share

    shutil.rmtree(conftest.SESSION_HOME, ignore_errors=True)
    os.environ["SIMEVAL_HOME"] = home
    import predictors.train as T
    from simeval.app.cli import main

    T.PROFILES["default"] = profile()
    argv = sys.argv[1:]
    if os.environ.get("SIMEVAL_TEST_INTERRUPT_AT_EPOCH"):
        with _interrupted(int(os.environ["SIMEVAL_TEST_INTERRUPT_AT_EPOCH"])):
            code = main(argv)
        if code != 130:
            sys.exit(f"ddp_entry: the interrupted run exited {code}, not 130")
        argv = [*argv, "--resume"]
    sys.exit(main(argv))
