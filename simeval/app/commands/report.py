"""`simeval report RUN_DIR [RUN_DIR ...] --out DIR`: the static report site of run folders (simeval.site).

The shell's part: the paper's Table I figures (simeval.app.table_i) and, when the runs hold an open-loop and a
closed-loop run, `simeval compare`'s rank statistics (simeval.app.comparison), handed to the core's builder.
Every closed-loop run (simeval highway, simeval replay) and every simeval nuscenes run calls `write_run_report`
on its --out unless --no-report.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from simeval.app.comparison import compare_runs
from simeval.app.table_i import PAPER_COLUMNS, PAPER_ROWS
from simeval.compare import Correlation
from simeval.errors import UserError
from simeval.run_files import kind_of
from simeval.site.build import PaperFigures, build_report

REPORT_DIR = "report"  # in a run's --out: the site its command writes
REPORT_BOOTSTRAP = 200  # resamples of the report's open- vs closed-loop intervals (simeval compare: 1000 by default)


def paper_figures() -> PaperFigures:
    """The paper's Table I figures by (row label, set size; None for the physics baselines: any size)."""
    return {(row.label, row.modes): dict(zip(PAPER_COLUMNS, row.paper)) for row in PAPER_ROWS if row.paper}


def correlations_of(folders: Sequence[Path]) -> tuple[tuple[Correlation, ...], list[str]]:
    """simeval compare's correlations of the runs (none without an open- and a closed-loop run), and why those
    left out could not be compared. All closed-loop runs together first (an environment with fewer than three
    predictors in common is left out); when that fails (two runs of one environment share no episode, say), each
    closed-loop run with the open-loop runs on its own."""
    kinds = {f: kind_of(f) for f in folders}
    opened = [f for f, k in kinds.items() if k == "open"]
    closed = [f for f, k in kinds.items() if k == "closed"]
    if not opened or not closed:
        return (), []
    try:
        result = compare_runs(opened + closed, bootstrap=REPORT_BOOTSTRAP)
        return result.correlations, [f"{env}: {why}" for env, why in result.skipped.items()]
    except UserError:
        pass
    correlations: list[Correlation] = []
    why_not = []
    for run in closed:
        try:
            correlations += compare_runs(opened + [run], bootstrap=REPORT_BOOTSTRAP).correlations
        except UserError as exc:
            why_not.append(f"{run}: {exc}")
    return tuple(correlations), why_not


def report(folders: Sequence[Path], out: Path) -> Path:
    """Build the site of `folders` in `out`; its index.html."""
    for folder in folders:
        kind_of(folder)  # one line for a folder that is not a run, before the comparison reads them
    correlations, why_not = correlations_of(folders)
    for why in why_not:
        print(f"simeval report: not compared open vs closed loop: {why}", file=sys.stderr)
    return build_report(folders, out, paper=paper_figures(), correlations=correlations)


def write_run_report(out: Path) -> Path | None:
    """The report of a command's own run in out/report/, its path printed; a report that cannot be built is one
    line on stderr (the run's results stay as they are) and None."""
    try:
        index = report([out], out / REPORT_DIR)
    except (UserError, OSError) as exc:
        print(f"simeval: no report written ({exc})", file=sys.stderr)
        return None
    print(f"report: {index} (open it in a browser; no server needed)")
    return index


def run(args: argparse.Namespace) -> int:
    index = report([Path(r) for r in args.runs], Path(args.out))
    print(f"report: {index} (open it in a browser; no server needed, the folder can be moved)")
    return 0
