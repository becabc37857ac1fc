"""Training cost of the default profile: seconds per model, best validation loss, and open-loop metrics.

    python benchmarks/training.py                       # image, text, joint of the default profile, fresh caches
    python benchmarks/training.py --variants            # also what the default's subsampling costs in accuracy
    python benchmarks/training.py --home /tmp/bench     # where caches and checkpoints go (default: a temp folder)
    python benchmarks/training.py --home /tmp/bench --head linear   # the other head, on the features cached there

Runs in a fresh SIMEVAL_HOME (the embedded dataset is linked in, not regenerated) so every
frozen feature is computed, as on a fresh machine. Prints one row per model: wall seconds
(features + training), samples, best validation loss and epoch, and minADE_5 / minFDE_1 /
MissRate_5 on a seeded subset of the val split (as many samples as the selection subset; val chose
nothing: the best epoch is selected on train_val). Uses the load average
to flag a busy machine: timings on shared cores are upper bounds.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from predictors.kinds import HEAD_NAMES


def _metrics(folder: Path, dataroot, version) -> dict[str, float]:
    from predictors import train as T
    from predictors.models import load_checkpoint
    from simeval.app.zoo import open_source
    from simeval.metric.open_loop import evaluate

    p = load_checkpoint(folder)
    cfg = p.config
    src = open_source(dataroot, version, "val")
    tokens = T.subset(src.tokens, cfg["train_config"]["max_val"], cfg["seed"])
    scenes = T._scenes(src, tokens)
    m = evaluate(scenes, p.predict(scenes))
    k = list(m.ks)
    return {"minADE_5": float(m.min_ade[:, k.index(5)].mean()), "minFDE_1": float(m.min_fde[:, k.index(1)].mean()),
            "MissRate_5": float(m.miss[:, k.index(5)].mean())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--home", help="SIMEVAL_HOME for the run (default: a new temporary folder)")
    ap.add_argument("--variants", action="store_true", help="also train the larger variants that price the default's shortcuts")
    ap.add_argument("--dataroot", help="nuScenes dataroot (default: the embedded dataset)")
    ap.add_argument("--version")
    ap.add_argument("--head", choices=HEAD_NAMES, help="head of the three models (default: the profile's)")
    args = ap.parse_args()

    from simeval.paths import cache_dir

    data = cache_dir() / "data"
    home = Path(args.home or tempfile.mkdtemp(prefix="simeval-bench-"))
    home.mkdir(parents=True, exist_ok=True)
    if args.dataroot is None and not (home / "data").exists():
        from scenarios.embedded import default_dataroot

        default_dataroot()  # generated once into the real cache, then linked
        (home / "data").symlink_to(data, target_is_directory=True)
    os.environ["SIMEVAL_HOME"] = str(home)

    from predictors.models import read_config
    from simeval.app.zoo import ensure_trained, train_model

    rows = []
    load0 = os.getloadavg()[0]
    t_all = time.perf_counter()
    for model in ("image", "text", "joint"):
        t0 = time.perf_counter()
        folder = ensure_trained(model, dataroot=args.dataroot, version=args.version, head=args.head)
        rows.append((model, f"default {read_config(folder)['head']['kind']}", time.perf_counter() - t0, read_config(folder),
                     folder))
    total = time.perf_counter() - t_all
    if args.variants:
        for model, kw in (("image", {"max_train": 4000}), ("text", {"max_train": 4000})):
            t0 = time.perf_counter()
            folder = train_model(model, dataroot=args.dataroot, version=args.version, out=home / f"variant-{model}", **kw)
            rows.append((model, f"max_train={kw['max_train']}", time.perf_counter() - t0, read_config(folder), folder))
    load1 = os.getloadavg()[0]

    print(f"\ndefault profile, image + text + joint: {total:.0f} s wall (load average {load0:.1f} at start, {load1:.1f} at end; "
          f"{os.cpu_count()} cores)")
    header = f"{'model':<8} {'setting':<16} {'seconds':>8} {'train/val':>11} {'best val loss':>14} {'epoch':>6} {'minADE_5':>9} {'minFDE_1':>9} {'MR_5':>6}"
    print(header)
    print("-" * len(header))
    for model, setting, secs, cfg, folder in rows:
        m = _metrics(folder, args.dataroot, args.version)
        tr = cfg["training"]
        print(f"{model:<8} {setting:<16} {secs:>8.0f} {cfg['data']['train_samples']:>5}/{cfg['data']['val_samples']:<5} "
              f"{tr['best_val_loss']:>14.4f} {tr['best_epoch']:>6} {m['minADE_5']:>9.2f} {m['minFDE_1']:>9.2f} {m['MissRate_5']:>6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
