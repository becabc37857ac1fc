"""Fixed trajectory sets for CoverNet: greedy set cover of training futures, the official nuScenes files, caching.

CoverNet classifies over a fixed set of trajectories that covers the training
futures: every future lies within epsilon of some member under the max
pointwise distance. The greedy cover (take the trajectory that covers the most
still-uncovered futures, repeat) is CoverNet's construction; the official
nuScenes sets `epsilon_8.pkl`, `epsilon_4.pkl`, `epsilon_2.pkl` hold 64, 415
and 2206 trajectories. Those pickles are read with `load_official`, a
restricted unpickler that accepts lists of float arrays (nested lists or numpy
float arrays) and refuses every other global, so a crafted file cannot run
code. `select_trajectory_set` is the one choice every command makes: a file
given by --trajectory-set, else for --modes the official file when it lies in
`cache_dir()/trajectory_sets/`, else the greedy cover of the training futures.
"""
from __future__ import annotations

import io
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simeval.errors import UserError
from simeval.scene import FUTURE_STEPS
from simeval.source import SceneSource
from simeval.storage import replacing, sha256_hex

MODES_TO_EPSILON = {64: 8.0, 415: 4.0, 2206: 2.0}  # official set size -> its tolerance [m]
EPSILON_TO_MODES = {v: k for k, v in MODES_TO_EPSILON.items()}
COVER_VERSION = "greedy-maxdist-v1"  # bump when the construction changes (part of the cache key)
MAX_CANDIDATES = 20000  # futures used for the cover; more are subsampled (seeded) to bound memory


@dataclass(frozen=True)
class TrajectorySet:
    """A fixed set of K trajectories the CoverNet head classifies over.

    trajectories: (K, 12, 2) float32 [m], agent frame, 0.5 s .. 6 s at 2 Hz.
    epsilon_m:    [m] cover tolerance it was built for (None when unknown).
    source:       where it came from ("greedy cover of <fingerprint>" or a file path).
    official:     read from a file in the official nuScenes format (`load_official`); False: a greedy cover.
    """

    trajectories: np.ndarray
    epsilon_m: float | None = None
    source: str = ""
    official: bool = False

    def __post_init__(self) -> None:
        traj = np.ascontiguousarray(np.asarray(self.trajectories, dtype=np.float32))
        if traj.ndim != 3 or traj.shape[1:] != (FUTURE_STEPS, 2) or len(traj) == 0:
            raise ValueError(f"TrajectorySet.trajectories: expected shape (K>0, {FUTURE_STEPS}, 2), got {traj.shape}")
        if not np.all(np.isfinite(traj)):
            raise ValueError("TrajectorySet.trajectories: contains NaN or inf")
        traj.setflags(write=False)
        object.__setattr__(self, "trajectories", traj)

    def __len__(self) -> int:
        return len(self.trajectories)

    @property
    def sha(self) -> str:
        """Content hash (sha256 of the float32 trajectories, first 16 hex digits): checkpoints record it."""
        return sha256_hex(self.trajectories.tobytes())

    @property
    def label(self) -> str:
        """What tables and errors call it: "official epsilon_8.pkl", "my_set.pkl" (a file of the user's) or
        "greedy cover 8 m"."""
        return set_label(self.source, self.epsilon_m, self.official)


def set_label(source: str, epsilon_m: float | None, official: bool) -> str:
    """TrajectorySet.label of a set described by its fields (as a checkpoint's training record holds them).

    official: read from a file in the official format; it is called "official" only under an official file name
    (epsilon_8.pkl, epsilon_4.pkl, epsilon_2.pkl), any other file, a user's own set, by its file name."""
    if official:
        name = Path(source).name
        return f"official {name}" if name in {official_file_name(e) for e in EPSILON_TO_MODES} else name
    return "greedy cover" if epsilon_m is None else f"greedy cover {epsilon_m:g} m"


def _lengths(d: np.ndarray) -> np.ndarray:
    """(..., 2) differences -> (...) [m] their Euclidean lengths (one formula: greedy_cover's pruning relies on it)."""
    return np.sqrt((d ** 2).sum(-1))


def max_pointwise_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, T, 2), (M, T, 2) -> (N, M) [m]: max over time of the Euclidean distance."""
    return _lengths(a[:, None] - b[None]).max(-1)  # (N, M, T) -> (N, M)


def greedy_cover(futures: np.ndarray, epsilon_m: float, pruned: bool = True) -> np.ndarray:
    """Indices of a greedy epsilon-cover of `futures` (N, T, 2) under the max pointwise distance.

    Candidates are the futures themselves. A future l is covered by k when
    max_t |k_t - l_t| < epsilon. Each step takes the candidate covering the most
    uncovered futures (lowest index on ties), so the result is deterministic.
    Returns (K,) int64 indices in selection order. pruned=False computes every pair's distance at every step (the
    reference `benchmarks/trajectory_sets.py` times the pruned cover against: the same indices).
    """
    futures = np.asarray(futures, dtype=np.float32)
    if futures.ndim != 3 or futures.shape[-1] != 2 or len(futures) == 0:
        raise ValueError(f"greedy_cover: expected futures of shape (N>0, T, 2), got {futures.shape}")
    if not epsilon_m > 0:
        raise ValueError(f"greedy_cover: epsilon must be positive, got {epsilon_m!r}")
    n = len(futures)
    from scipy import sparse

    chunk = max(8, 1_000_000 // n)  # rows per distance block: ~100 MB of temporaries
    last = futures[:, -1]  # (N, 2)

    rows, cols = [], []
    for start in range(0, n, chunk):  # the cover relation is symmetric; store it sparse
        a = futures[start:start + chunk]
        if pruned:
            # the last step's distance first: one of the max's terms, computed by the same `_lengths`, so a pair it
            # puts at epsilon or more is uncovered in the whole block too; only the pairs left get every step (the
            # same cover in ~1/3 of the time: benchmarks/trajectory_sets.py)
            r, c = np.nonzero(_lengths(last[start:start + chunk, None] - last[None]) < epsilon_m)  # (c, N) pairs
            within = _lengths(a[r] - futures[c]).max(-1) < epsilon_m
            r, c = r[within], c[within]
        else:
            r, c = np.nonzero(max_pointwise_distance(a, futures) < epsilon_m)
        rows.append(r + start)
        cols.append(c)
    r, c = np.concatenate(rows), np.concatenate(cols)
    cover = sparse.csr_matrix((np.ones(len(r), dtype=np.int32), (r, c)), shape=(n, n))
    counts = np.asarray(cover.sum(axis=1)).ravel().astype(np.int64)  # uncovered futures each candidate covers
    uncovered = np.ones(n, dtype=bool)
    chosen = []
    while uncovered.any():
        j = int(np.argmax(counts))
        chosen.append(j)
        newly = cover.indices[cover.indptr[j]:cover.indptr[j + 1]]
        newly = newly[uncovered[newly]]
        uncovered[newly] = False
        # every candidate that covered a newly covered future now covers one fewer (symmetry: column = row)
        dec = np.bincount(np.concatenate([cover.indices[cover.indptr[i]:cover.indptr[i + 1]] for i in newly]), minlength=n)
        counts -= dec
    return np.asarray(chosen, dtype=np.int64)


def build_cover_set(futures: np.ndarray, epsilon_m: float, source: str = "", seed: int = 0) -> TrajectorySet:
    """Greedy cover of training futures (N, 12, 2) at `epsilon_m` [m]; more than MAX_CANDIDATES are subsampled."""
    futures = np.asarray(futures, dtype=np.float32)
    if len(futures) > MAX_CANDIDATES:
        idx = np.sort(np.random.default_rng(seed).choice(len(futures), MAX_CANDIDATES, replace=False))
        futures = futures[idx]
    idx = greedy_cover(futures, epsilon_m)
    return TrajectorySet(futures[idx], epsilon_m, source or f"greedy cover of {len(futures)} futures")


def covers(tset: TrajectorySet, futures: np.ndarray) -> np.ndarray:
    """(N,) bool: whether each future lies within the set's epsilon of some member."""
    if tset.epsilon_m is None:
        raise ValueError("covers: the trajectory set has no epsilon")
    futures = np.asarray(futures, dtype=np.float32)
    return np.concatenate([(max_pointwise_distance(futures[s:s + 512], tset.trajectories) < tset.epsilon_m).any(1)
                           for s in range(0, len(futures), 512)])


# --- the official nuScenes files -----------------------------------------------------------------


class RefusedPickle(pickle.UnpicklingError):
    """A pickle asked for something a trajectory-set file may not contain."""


class _SafeUnpickler(pickle.Unpickler):
    """Allows only what a list of float arrays needs: numpy's array reconstruction with float dtypes."""

    _RECONSTRUCT = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct")}
    _DTYPE = {("numpy", "dtype")}
    _NDARRAY = {("numpy", "ndarray")}
    _FROMBUFFER = {("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer")}  # protocol 5
    _CODECS = {("_codecs", "encode")}  # protocols 0-2 store an array's bytes as a latin-1 str

    def find_class(self, module: str, name: str):
        if (module, name) in self._RECONSTRUCT:
            return _checked_reconstruct
        if (module, name) in self._FROMBUFFER:
            return _checked_frombuffer
        if (module, name) in self._CODECS:
            return _latin1_bytes
        if (module, name) in self._DTYPE:
            return _checked_dtype
        if (module, name) in self._NDARRAY:
            return np.ndarray
        raise RefusedPickle(
            f"refusing to load {module}.{name}: a trajectory-set file may only hold lists of float arrays")


def _checked_reconstruct(subtype, shape, dtype):
    from numpy.core.multiarray import _reconstruct

    if subtype is not np.ndarray:
        raise RefusedPickle(f"refusing to build an array of type {subtype!r}")
    return _reconstruct(np.ndarray, shape, _checked_dtype(dtype))


def _checked_frombuffer(buffer, dtype, shape, order):
    return np.frombuffer(bytes(buffer), dtype=_checked_dtype(dtype)).reshape(shape, order=order).copy()


def _latin1_bytes(text, encoding="latin1"):
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise RefusedPickle(f"refusing _codecs.encode({type(text).__name__}, {encoding!r})")
    return text.encode("latin1")


def _checked_dtype(spec, align=False, copy=False):
    if isinstance(spec, np.dtype):
        dt = spec
    elif isinstance(spec, (str, bytes)):
        dt = np.dtype(spec.decode() if isinstance(spec, bytes) else spec)
    else:
        raise RefusedPickle(f"refusing dtype {spec!r}")
    if dt.kind not in "fiub" or dt.hasobject:  # 'b' appears in the byte-placeholder dtype numpy pickles use
        raise RefusedPickle(f"refusing array dtype {dt} (only numeric arrays are allowed)")
    return np.dtype(dt, align, copy)


def safe_unpickle(data: bytes):
    """Unpickle `data` allowing only builtin containers, numbers and numeric numpy arrays."""
    return _SafeUnpickler(io.BytesIO(data)).load()


def load_official(path: str | Path) -> TrajectorySet:
    """Load an official nuScenes trajectory set (`epsilon_8.pkl` etc.): a list of (12, 2) float arrays / lists."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"trajectory-set file not found: {path}")
    try:
        obj = safe_unpickle(path.read_bytes())
    except RefusedPickle as exc:
        raise UserError(f"{path}: not loaded: {exc}") from exc
    except Exception as exc:  # truncated or garbled file
        raise UserError(f"{path}: not a readable trajectory-set pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(obj, (list, tuple, np.ndarray)) or len(obj) == 0:
        raise UserError(f"{path}: expected a non-empty list of trajectories, got {type(obj).__name__}")
    try:
        arr = np.asarray([np.asarray(t, dtype=np.float64) for t in obj], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{path}: the trajectories are not all float arrays of one shape ({exc})") from exc
    if arr.ndim != 3 or arr.shape[1:] != (FUTURE_STEPS, 2):
        raise UserError(f"{path}: expected trajectories of shape (K, {FUTURE_STEPS}, 2), got {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=(1, 2)))
    if len(bad):
        raise UserError(f"{path}: {len(bad)} of its {len(arr)} trajectories hold NaN or inf, e.g. trajectory "
                        f"{bad[0]}; a trajectory set is finite positions [m]")
    eps = next((e for e in EPSILON_TO_MODES if Path(official_file_name(e)).stem == path.stem), None)
    return TrajectorySet(arr, eps, str(path), official=True)


def official_file_name(epsilon_m: float) -> str:
    """The name of the official nuScenes set for a tolerance [m]: 8 -> epsilon_8.pkl."""
    return f"epsilon_{epsilon_m:g}.pkl"


# --- building from a dataset, with a cache -------------------------------------------------------


def resolve_epsilon(modes: int | None = None, epsilon: float | None = None) -> float:
    """--modes 64|415|2206 or --epsilon 8|4|2 -> epsilon [m] (default 8, i.e. 64 official modes)."""
    if modes is not None and epsilon is not None:
        raise UserError("give --modes or --epsilon, not both")
    if epsilon is not None:
        if float(epsilon) not in EPSILON_TO_MODES:
            raise UserError(f"unsupported epsilon {epsilon!r}; choose one of 8, 4, 2 [m]")
        return float(epsilon)
    if modes is None:
        return 8.0
    if int(modes) not in MODES_TO_EPSILON:
        raise UserError(f"unsupported --modes {modes!r}; choose one of {', '.join(map(str, MODES_TO_EPSILON))}")
    return MODES_TO_EPSILON[int(modes)]


def training_futures(source: SceneSource) -> np.ndarray:
    """(N, 12, 2) [m] agent-frame futures of every token of `source`; tokens with less than 6 s are skipped."""
    out = [fut for fut in (source.future_xy(token) for token in source.tokens)
           if fut is not None and len(fut) == FUTURE_STEPS]
    if not out:
        raise UserError(f"no token of split {getattr(source, 'split', '?')!r} has a full 6 s future; "
                        "cannot build a trajectory set")
    return np.asarray(out, dtype=np.float32)


def select_trajectory_set(source: SceneSource | None, modes: int | None = None, epsilon: float | None = None,
                          path: str | Path | None = None) -> TrajectorySet:
    """The set of --trajectory-set FILE (`path`, an official-format pickle), else `trajectory_set_for` `source`
    and --modes / --epsilon. source: the training split; not read (None is fine) when `path` is given."""
    if path is not None:
        if modes is not None or epsilon is not None:
            raise UserError("give --trajectory-set or --modes / --epsilon, not both")
        return load_official(path)
    return trajectory_set_for(source, modes=modes, epsilon=epsilon)


def trajectory_set_for(source: SceneSource, modes: int | None = None, epsilon: float | None = None, cache: Path | None = None) -> TrajectorySet:
    """The set --modes (default 64) or --epsilon selects for `source` (its training split).

    --modes: the official nuScenes file (epsilon_8.pkl for 64, ...) when it lies in the folder
    `cache_dir()/trajectory_sets` (or `cache`), where a user puts the downloaded files; else, and always for
    --epsilon, the greedy cover of the source's futures, cached in that folder keyed by the source
    fingerprint, split, epsilon and the construction version (the file holds only a float32 array: np.load
    without pickle).
    """
    from simeval.paths import cache_dir

    eps = resolve_epsilon(modes, epsilon)
    folder = Path(cache) if cache is not None else cache_dir() / "trajectory_sets"
    folder.mkdir(parents=True, exist_ok=True)
    official = folder / official_file_name(eps)
    if epsilon is None and official.is_file():
        return load_official(official)
    split = getattr(source, "split", "train")
    key = sha256_hex(f"{source.fingerprint}|{split}|{eps}|{COVER_VERSION}")
    path = folder / f"eps{eps:g}_{key}.npy"
    label = f"greedy cover (eps {eps:g} m) of the {split} futures of {source.fingerprint}"
    if path.is_file():
        return TrajectorySet(np.load(path, allow_pickle=False), eps, label)
    tset = build_cover_set(training_futures(source), eps, label)
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, tset.trajectories, allow_pickle=False)
    return tset
