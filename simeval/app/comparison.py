"""Open- vs closed-loop rank statistics of run folders: what `simeval compare RUN...` reads, computes and writes.

An open-loop run is a `simeval nuscenes` folder (metrics.json and each row's samples_<row>.csv), a closed-loop run
a `simeval highway` or `simeval replay` folder (run.json and episodes.jsonl). A predictor is matched across them by
its name: the open-loop row's method and the closed-loop row's label (`simeval.closed_loop.row_label`: `joint`,
`joint[safe]`); `--rename DIR OLD NEW` tells apart variants that share a name (a text model and its MTP variant are
both `text`) in the run DIR or in every run under the folder DIR. The statistics are simeval.compare's, per open-loop metric and closed-loop environment, over the
samples and the episodes every compared predictor has.
"""
from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from simeval.run_files import KEY_FIELDS
from simeval.app.runs import EPISODES_FILE, RUN_FILE, read_episodes, read_run_settings
from simeval.run_files import METRICS_FILE, kind_of
from simeval.closed_loop import row_label
from simeval.compare import (CORRELATION_HEADERS, EXACT_MAX_PREDICTORS, Correlation, correlate_metrics,
                             format_interval)
from simeval.errors import UserError
from simeval.report import format_table, read_metrics_json, read_samples_csv
from simeval.storage import replacing, write_json_atomic

MIN_PREDICTORS = 3  # below it a rank correlation says nothing at all
RESULTS = ("compare.json", "compare.csv")
_SAME_TOLERANCE = 1e-9  # two runs' values of one predictor differ beyond this: they are not the same predictor
_EPISODE_FIELDS = tuple(k for k in KEY_FIELDS if k not in ("policy", "select"))  # an episode's identity, any policy


@dataclass(frozen=True)
class OpenLoop:
    """The per-sample open-loop values of the predictors of one or more runs.

    values: {predictor: {token: {metric: value}}}, metric names as Table I's (minADE_5, MissRate_5, ...).
    metrics: the metric names every predictor has, in the files' order.
    """

    values: dict[str, dict[str, dict[str, float]]]
    metrics: tuple[str, ...]


@dataclass(frozen=True)
class ClosedLoop:
    """The per-episode scores of one environment's runs: {label: {episode key: score}}; environment: its name
    ("highway-fast-v0", "nuscenes-replay", "nuscenes-replay (idm agents)")."""

    environment: str
    scores: dict[str, dict[tuple, float]]


def _renamed(name: str, folder: Path, renames: dict[tuple[Path, str], str]) -> str:
    """`name` as --rename gives it in `folder`: by the rename of the run itself or of the nearest folder above it."""
    for where in (folder.resolve(), *folder.resolve().parents):
        if (where, name) in renames:
            return renames[(where, name)]
    return name


def _merge(into: dict[str, dict], name: str, values: dict, folder: Path, what: str, differ) -> None:
    """Add a predictor's values from `folder`; one already read from another run must agree where both have
    values (the same baseline in two runs), else the two are different predictors under one name."""
    if name not in into:
        into[name] = dict(values)
        return
    for key in values.keys() & into[name].keys():
        if differ(values[key], into[name][key]):
            raise UserError(f"{folder}: {name} differs from the {name} of an earlier run ({what} {key}); they are "
                            f"different predictors under one name: tell them apart with --rename {folder} {name} NEW")
    into[name].update(values)


def read_open_loop(folders: Sequence[Path], renames: dict[tuple[Path, str], str]) -> OpenLoop:
    """The per-sample values of every row of the open-loop runs in `folders`."""
    values: dict[str, dict[str, dict[str, float]]] = {}
    metrics: list[str] | None = None
    for folder in folders:
        try:
            _, results = read_metrics_json(folder / METRICS_FILE)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise UserError(f"{folder / METRICS_FILE}: damaged, not simeval nuscenes' results ({exc})") from exc
        for result in results:
            if not result.samples_file:
                raise UserError(f"{folder}: {result.method} has no per-sample file (the run was written before "
                                "simeval nuscenes wrote samples_<row>.csv); run simeval nuscenes again")
            try:
                tokens, columns = read_samples_csv(folder / result.samples_file)
            except (OSError, ValueError) as exc:
                raise UserError(f"{folder / result.samples_file}: cannot be read ({exc})") from exc
            names = list(columns)
            metrics = names if metrics is None else [m for m in metrics if m in columns]
            rows = {t: {m: float(columns[m][i]) for m in names} for i, t in enumerate(tokens)}
            _merge(values, _renamed(result.method, folder, renames), rows, folder, "sample",
                   lambda a, b: any(abs(a[m] - b[m]) > _SAME_TOLERANCE for m in a.keys() & b.keys()))
    return OpenLoop(values, tuple(metrics or ()))


def environment_of(settings: dict[str, Any]) -> str:
    """A closed-loop run's environment: run.json's env, with the replay agents when they are not the logged ones."""
    env = str(settings.get("env", "?"))
    agents = settings.get("agents")
    return env if agents in (None, "log") else f"{env} ({agents} agents)"


def read_closed_loop(folders: Sequence[Path], renames: dict[tuple[Path, str], str]) -> list[ClosedLoop]:
    """The per-episode scores of the closed-loop runs in `folders`, one ClosedLoop per environment (in the order
    first met); episodes that recorded an error or have no score are left out."""
    by_env: dict[str, dict[str, dict[tuple, float]]] = {}
    for folder in folders:
        env = environment_of(read_run_settings(folder / RUN_FILE))
        per_label: dict[str, dict[tuple, float]] = {}
        for row in read_episodes(folder / EPISODES_FILE, warn=True):
            if row.get("error") or row.get("score") is None:
                continue
            label = _renamed(row_label(row["policy"], row.get("select")), folder, renames)
            per_label.setdefault(label, {})[tuple(row.get(k) for k in _EPISODE_FIELDS)] = float(row["score"])
        scores = by_env.setdefault(env, {})
        for label, episodes in per_label.items():
            _merge(scores, label, episodes, folder, "episode", lambda a, b: abs(a - b) > _SAME_TOLERANCE)
    return [ClosedLoop(env, scores) for env, scores in by_env.items()]


@dataclass(frozen=True)
class Comparison:
    """The result of `compare`: every Correlation, and per environment what it was computed on.

    correlations: one per (environment, metric), environments in run order, metrics in the files' order.
    predictors:   {environment: the compared predictors, in name order}.
    unmatched:    {environment: names only one side has (open-loop rows and closed-loop labels), sorted}.
    skipped:      {environment: why it was not compared} for those with fewer than MIN_PREDICTORS in common.
    """

    correlations: tuple[Correlation, ...]
    predictors: dict[str, tuple[str, ...]]
    unmatched: dict[str, tuple[str, ...]]
    skipped: dict[str, str] = field(default_factory=dict)


def _shared(keys: Sequence[set], what: str, environment: str, names: Sequence[str]) -> list:
    common = set.intersection(*keys)
    if not common:
        raise UserError(f"{environment}: {', '.join(names)} share no {what}; run them on the same "
                        f"{'samples (the same split and --limit)' if what == 'sample' else 'episodes (seeds or tokens)'}")
    return sorted(common, key=lambda k: tuple("" if v is None else str(v) for v in k) if isinstance(k, tuple) else k)


def compare(open_loop: OpenLoop, closed_loop: Sequence[ClosedLoop], exclude: Sequence[str] = (),
            metrics: Sequence[str] | None = None, bootstrap: int = 1000, permutations: int = 10_000,
            seed: int = 0) -> Comparison:
    """Correlations of each open-loop metric (default: all of them) with the closed-loop score, per environment,
    over the predictors both sides have (less `exclude`). An environment with fewer than MIN_PREDICTORS of them
    is skipped (`Comparison.skipped` says why: a run of many predictors still being filled, say); UserError when
    every environment is, or the predictors of one share no sample or episode."""
    metrics = list(open_loop.metrics if metrics is None else metrics)
    unknown = [m for m in metrics if m not in open_loop.metrics]
    if unknown:
        raise UserError(f"--metrics {unknown[0]}: not an open-loop metric of these runs ({', '.join(open_loop.metrics)})")
    correlations, predictors, unmatched, skipped = [], {}, {}, {}
    for env in closed_loop:
        names = sorted((open_loop.values.keys() & env.scores.keys()) - set(exclude))
        unmatched[env.environment] = tuple(sorted((open_loop.values.keys() ^ env.scores.keys()) - set(exclude)))
        if len(names) < MIN_PREDICTORS:
            have = f"only {', '.join(names)}" if names else "none"
            skipped[env.environment] = (f"{len(names)} predictor(s) in both the open- and the closed-loop runs "
                                        f"({have}); a rank correlation needs at least {MIN_PREDICTORS}")
            continue
        predictors[env.environment] = tuple(names)
        tokens = _shared([set(open_loop.values[n]) for n in names], "sample", env.environment, names)
        episodes = _shared([set(env.scores[n]) for n in names], "episode", env.environment, names)
        per_episode = np.array([[env.scores[n][e] for e in episodes] for n in names])  # (n, E)
        per_sample = {m: np.array([[open_loop.values[n][t][m] for t in tokens] for n in names])  # (n, S)
                      for m in metrics}
        correlations += correlate_metrics(per_sample, env.environment, names, per_episode, bootstrap, permutations,
                                          seed)
    if not predictors:
        env, why = next(iter(skipped.items()))
        raise UserError(f"{env}: {why}")
    return Comparison(tuple(correlations), predictors, unmatched, skipped)


def compare_runs(folders: Sequence[Path], renames: Sequence[tuple[str, str, str]] = (), **options: Any) -> Comparison:
    """`compare` of run folders: at least one open-loop and one closed-loop run; renames: (folder, old, new)."""
    folders = [Path(f) for f in folders]
    kinds = [kind_of(f) for f in folders]
    renamed = {}
    for folder, old, new in renames:
        where = Path(folder).resolve()
        if not any(where == f.resolve() or where in f.resolve().parents for f in folders):
            raise UserError(f"--rename {folder} {old} {new}: {folder} is neither one of the runs given nor a folder above one")
        renamed[(where, old)] = new
    opened = [f for f, k in zip(folders, kinds) if k == "open"]
    closed = [f for f, k in zip(folders, kinds) if k == "closed"]
    if not opened or not closed:
        missing = "an open-loop run (simeval nuscenes)" if not opened else "a closed-loop run (simeval highway / replay)"
        raise UserError(f"needs {missing} among the runs given")
    return compare(read_open_loop(opened, renamed), read_closed_loop(closed, renamed), **options)


def comparison_table(result: Comparison) -> str:
    """The readable table of a Comparison: one row per environment and metric, then how it was computed."""
    rows = [[c.metric, c.environment, c.n, format_interval(c.tau, c.tau_ci95), format_interval(c.rho, c.rho_ci95),
             "N/A" if math.isnan(c.p_tau) else f"{c.p_tau:.3g}", c.sign, c.verdict] for c in result.correlations]
    first = result.correlations[0]
    sampled = next((c for c in result.correlations if not c.exact), first)  # an exact one's count is n!, not this
    notes = []
    for env, names in result.predictors.items():
        c = next(c for c in result.correlations if c.environment == env)
        notes.append(f"{env}: {c.n} predictors ({', '.join(names)}), {c.samples} open-loop samples and {c.episodes} "
                     f"episode(s) each; scores " + ", ".join(f"{n} {s:.2f}" for n, s in zip(c.predictors, c.scores)))
        if result.unmatched.get(env):
            notes.append(f"  not compared (only one side has them): {', '.join(result.unmatched[env])}")
    notes += [f"{env}: not compared: {why}" for env, why in result.skipped.items()]
    how = (f"tau, rho: of the metric (lower is better) with the score (higher is better), so a negative value is "
           f"agreement; intervals: {first.bootstrap} bootstrap resamples of the samples and of the episodes (seed "
           f"{first.seed}); p: two-sided permutation test of tau, "
           + ("exact over all pairings" if all(c.exact for c in result.correlations)
              else f"exact up to {EXACT_MAX_PREDICTORS} predictors, else {sampled.permutations} seeded random pairings"))
    return "\n".join([format_table(CORRELATION_HEADERS, rows, title="Open loop vs closed loop: do the rankings agree?",
                                   left_columns=(0, 1, 2, 6, 7)), "", *notes, how])  # the words left, numbers right


CSV_COLUMNS = ["metric", "environment", "n", "predictors", "samples", "episodes", "tau", "tau_lo", "tau_hi", "rho",
               "rho_lo", "rho_hi", "p_tau", "p_rho", "exact", "permutations", "bootstrap", "seed", "sign", "verdict"]


def _record(c: Correlation) -> dict[str, Any]:
    return {**asdict(c), "n": c.n, "sign": c.sign, "verdict": c.verdict}


def write_comparison(out: Path, result: Comparison, settings: dict[str, Any]) -> list[Path]:
    """compare.json (settings, the compared predictors and every Correlation with its sign and verdict) and
    compare.csv (one row per Correlation), each written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    json_path = write_json_atomic(out / "compare.json", {
        "settings": settings, "predictors": result.predictors, "unmatched": result.unmatched,
        "skipped": result.skipped,
        "correlations": [_record(c) for c in result.correlations]}, indent=2)
    csv_path = out / "compare.csv"
    with replacing(csv_path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for c in result.correlations:
            w.writerow({"metric": c.metric, "environment": c.environment, "n": c.n, "predictors": ";".join(c.predictors),
                        "samples": c.samples, "episodes": c.episodes, "tau": c.tau, "tau_lo": c.tau_ci95[0],
                        "tau_hi": c.tau_ci95[1], "rho": c.rho, "rho_lo": c.rho_ci95[0], "rho_hi": c.rho_ci95[1],
                        "p_tau": c.p_tau, "p_rho": c.p_rho, "exact": int(c.exact), "permutations": c.permutations,
                        "bootstrap": c.bootstrap, "seed": c.seed, "sign": c.sign, "verdict": c.verdict})
    return [json_path, csv_path]
