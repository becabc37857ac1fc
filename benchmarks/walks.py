"""Parameter walks: how many of our files a command's options pass through, and how often the walk goes back to a
file it had left, before the predictor is loaded or the model built (the measurement of issue 21).

Two walks, each a command run in this process under `sys.setprofile`:

- `args`: `simeval highway --model text --decoder covernet --finetune frozen --episodes 1 --max-steps 2` (the two
  defaults given explicitly so their values can be followed). Followed values: the argparse Namespace our code is
  first called with, and its non-None model options among checkpoint / trajectory_set / decoder / mtp_modes /
  finetune / lora (here decoder and finetune; the other four are None in this command: None is one shared object
  and cannot be followed by identity).
- `train:model`: `simeval train --model text` (tiny profile). Followed value: the --model string.

The rule, the same for both:
1. The argv strings are built at run time, so each followed value is an object of its own (a string literal of the
   same text elsewhere in the code is another object).
2. A call counts when the called function is in our packages (simeval/, scenarios/, predictors/) and one of its
   parameters *carries* a followed value: is it (identity), or holds it one level down (an item of a
   list/tuple/set/dict, or an attribute of an object, a dataclass or Namespace included; `self` counts, so a method
   of a config that holds the value counts). A resumed generator counts once, at its first call. A generated
   dataclass `__init__` counts in the file of its class.
3. Recording ends at the first call of a function named `predict` or `forward` anywhere (the predictor is loaded,
   the model built), or when the command returns.
4. The counted calls give a sequence of files; consecutive calls in one file are one visit. Reported: the distinct
   files visited, and the re-entries: visits to a file that the walk had already left earlier in the sequence.

A cold run trains the text model on first use (the tiny test profile of tests/conftest.py, on the embedded
dataset); `--warm` runs the highway command a second time and measures that run, which finds the checkpoint.

    python benchmarks/walks.py [--walk args|train:model|all] [--warm] [--verbose]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OURS = tuple(str(ROOT / p) + os.sep for p in ("simeval", "scenarios", "predictors"))
MODEL_OPTIONS = ("checkpoint", "trajectory_set", "decoder", "mtp_modes", "finetune", "lora")
STOP_AT = {"predict", "forward"}
_GENERATOR_FLAGS = 0x20 | 0x80 | 0x200  # CO_GENERATOR, CO_COROUTINE, CO_ASYNC_GENERATOR


def fresh(text: str) -> str:
    """`text` as a new string object (not the interned literal another module may hold)."""
    return "".join(list(text))


def _followable(value) -> bool:
    return value is not None and not isinstance(value, (bool, int, float))


class Walk:
    """Records the files of the calls that carry the followed values (the rule of the module docstring)."""

    def __init__(self, follow_first_namespace: bool = False, options=MODEL_OPTIONS) -> None:
        self.followed: dict[int, object] = {}  # id -> value (held, so no id is reused)
        self.follow_first_namespace = follow_first_namespace
        self.options = options
        self.calls: list[tuple[str, str]] = []  # (file, function) of every counted call
        self.stopped_at: str | None = None
        self._generators: set = set()

    def follow(self, value) -> None:
        if _followable(value):
            self.followed[id(value)] = value

    def _carries(self, value) -> bool:
        if id(value) in self.followed:
            return True
        if isinstance(value, dict):
            members = list(value.values()) + list(value.keys())
        elif isinstance(value, (list, tuple, set, frozenset)):
            members = list(value)
        else:
            try:
                members = list(vars(value).values())
            except TypeError:
                members = [getattr(value, s, None) for s in getattr(type(value), "__slots__", ())]
        return any(id(m) in self.followed for m in members)

    def _file_of(self, frame) -> str | None:
        path = frame.f_code.co_filename
        if not path.startswith("<"):
            return path if path.startswith(OURS) else None
        this = frame.f_locals.get("self")  # a generated dataclass __init__: the file of its class
        module = sys.modules.get(type(this).__module__) if this is not None else None
        path = getattr(module, "__file__", None) or ""
        return path if path.startswith(OURS) else None

    def hook(self, frame, event, arg) -> None:
        if event != "call" or self.stopped_at:
            return
        code = frame.f_code
        if code.co_name in STOP_AT:
            self.stopped_at = f"{code.co_qualname} in {os.path.relpath(code.co_filename, ROOT)}"
            sys.setprofile(None)  # the rest of the command runs at full speed
            return
        path = self._file_of(frame)
        if path is None:
            return
        if code.co_flags & _GENERATOR_FLAGS:
            if frame in self._generators:
                return  # a resumed generator
        n = code.co_argcount + code.co_kwonlyargcount + bool(code.co_flags & 0x04) + bool(code.co_flags & 0x08)
        local = frame.f_locals
        params = [local[name] for name in code.co_varnames[:n] if name in local]
        if self.follow_first_namespace and not self.followed:
            for value in params:
                if isinstance(value, argparse.Namespace):
                    self.follow(value)
                    for option in self.options:
                        self.follow(getattr(value, option, None))
                    break
        if not self.followed:
            return
        if any(self._carries(v) for v in params):
            if code.co_flags & _GENERATOR_FLAGS:
                self._generators.add(frame)
            self.calls.append((os.path.relpath(path, ROOT), code.co_qualname))

    def run(self, fn):
        sys.setprofile(self.hook)
        try:
            return fn()
        finally:
            sys.setprofile(None)

    def visits(self) -> list[str]:
        out: list[str] = []
        for path, _ in self.calls:
            if not out or out[-1] != path:
                out.append(path)
        return out

    def report(self, name: str, verbose: bool) -> dict:
        visits = self.visits()
        reentries = sum(1 for i, path in enumerate(visits) if path in visits[:i])
        result = {"walk": name, "followed": [type(v).__name__ for v in self.followed.values()],
                  "calls": len(self.calls), "files": len(set(visits)), "visits": len(visits), "reentries": reentries,
                  "stopped_at": self.stopped_at}
        print(f"{name}: {result['files']} distinct files, {reentries} re-entries ({len(visits)} visits, "
              f"{len(self.calls)} calls; followed {', '.join(result['followed'])}; stopped at {self.stopped_at})")
        if verbose:
            last = None
            for path, function in self.calls:
                print(("  " if path == last else "→ ") + f"{path}: {function}")
                last = path
        return result


@contextlib.contextmanager
def _tiny_home():
    """A fresh SIMEVAL_HOME that shares the user cache's embedded dataset, with the tiny test training profile."""
    sys.path.insert(0, str(ROOT / "tests"))
    with tempfile.TemporaryDirectory(prefix="walks-home-") as home:
        data = Path(os.environ.get("SIMEVAL_HOME") or Path.home() / ".cache" / "simeval") / "data"
        if data.is_dir():
            os.symlink(data, Path(home) / "data")
        saved = os.environ.get("SIMEVAL_HOME")
        os.environ["SIMEVAL_HOME"] = home
        import conftest  # noqa: F401  (its settings: offline hub, headless rendering)

        os.environ["SIMEVAL_HOME"] = home  # conftest points it at a folder of its own
        import predictors.train as T

        default = T.PROFILES["default"]
        T.PROFILES["default"] = conftest.tiny_training_profile()
        try:
            yield Path(home)
        finally:
            T.PROFILES["default"] = default
            if saved is None:
                os.environ.pop("SIMEVAL_HOME", None)
            else:
                os.environ["SIMEVAL_HOME"] = saved


def _main(argv: list[str]) -> int:
    from simeval.app.cli import main

    with contextlib.redirect_stdout(io.StringIO()):
        return main(argv)


def walk_args(home: Path, warm: bool, verbose: bool) -> dict:
    argv = [fresh(a) for a in ("highway", "--model", "text", "--decoder", "covernet", "--finetune", "frozen",
                                "--episodes", "1", "--baselines", "--workers", "1")]
    if warm:
        assert _main([*argv, "--out", str(home / "hw-cold")]) == 0
        argv = [fresh(a) for a in argv]
    walk = Walk(follow_first_namespace=True)
    code = walk.run(lambda: _main([*argv, "--out", str(home / "hw")]))
    assert code == 0, f"simeval {' '.join(argv)} exited {code}"
    return walk.report("args" + (" (warm)" if warm else ""), verbose)


def walk_train_model(home: Path, verbose: bool) -> dict:
    model = fresh("text")
    walk = Walk()
    walk.follow(model)
    code = walk.run(lambda: _main(["train", "--model", model, "--out", str(home / "train")]))
    assert code == 0, f"simeval train --model text exited {code}"
    return walk.report("train:model", verbose)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--walk", choices=["args", "train:model", "all"], default="all")
    parser.add_argument("--warm", action="store_true", help="args: measure a second run (the checkpoint cached)")
    parser.add_argument("--verbose", action="store_true", help="print every counted call")
    opts = parser.parse_args()
    if opts.walk in ("args", "all"):
        with _tiny_home() as home:  # each walk in a fresh cache: nothing trained or cached by the other
            walk_args(home, opts.warm, opts.verbose)
    if opts.walk in ("train:model", "all"):
        with _tiny_home() as home:
            walk_train_model(home, opts.verbose)


if __name__ == "__main__":
    main()
