"""The `simeval` console command: SIGINT and SIGTERM are handled from its first moment, before the command tree
(torch, the devkit, highway-env) is imported, and an interrupted command ends within HARD_EXIT_AFTER_S.

`simeval.app.cli.main` is the same command for callers in a process of their own (tests, `accelerate launch`):
it stops what it started, but only here may the whole process be ended and its child processes killed.
"""
from __future__ import annotations

import os
import sys

from simeval.app.interrupts import INTERRUPTED_EXIT, adopt_orphans, interrupts_raised, kill_children

HARD_EXIT_AFTER_S = 7.0  # [s] after an interrupt, what has not stopped by then is killed (the promise is 10 s)


def main(argv: list[str] | None = None) -> int:
    adopt_orphans()
    with interrupts_raised(hard_exit_after_s=HARD_EXIT_AFTER_S):
        try:
            from simeval.app.cli import main as command

            rc = command(argv)
        except KeyboardInterrupt:  # before the command's own handling began (while importing it)
            print("simeval: interrupted", file=sys.stderr)
            rc = INTERRUPTED_EXIT
        if rc == INTERRUPTED_EXIT:
            kill_children()  # the last resort for "no process left": whatever the orderly stop missed
            # the command has stopped what it started and closed its files; the interpreter's own teardown (torch,
            # Ray, thread joins) takes seconds on a busy machine, which an interrupted run has not got
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(rc)
        return rc


if __name__ == "__main__":
    sys.exit(main())
