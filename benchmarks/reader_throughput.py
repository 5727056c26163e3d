"""Rolls a second read by the streaming reader (``augment.open_dataset(...).batches``) against
``augment.dataset.load`` of the same fields, which reads everything at once (issue 12: datasets
at scale): for a few batch sizes and three field sets (the stored ``raw_counts`` alone; the
derived ``calibrated``; all four decoded poses), each time from opening the file (both verify
every shard first) to the last batch, best of ``--repeat``. Also rolls a second through
``ds[i]`` one roll at a time (a torch-style map dataset), and the peak of traced numpy
allocations (tracemalloc) of each way for ``calibrated``.

Generates ``--per-class`` rolls of each object (``etroll augment``) in a temporary directory,
or reads ``--dataset PATH``.

    python benchmarks/reader_throughput.py [--dataset rolls.h5 | --per-class 10]
                                           [--batch-sizes 1 8 32] [--repeat 3]

Target: at the largest batch size, the reader reads at least half as many rolls a second as
load for every field set (it holds one batch where load holds the dataset).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tracemalloc
from pathlib import Path

#: Target: reader rolls/s at the largest batch size / load's rolls/s, every field set
TARGET_RATIO = 0.5
FIELD_SETS = {"raw_counts": ("raw_counts",), "calibrated": ("calibrated",),
              "poses": ("theta", "palm_width", "object_pos", "object_quat")}


def best_s(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def peak_mb(fn) -> float:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def stream(path: Path, fields: tuple[str, ...], batch_size: int) -> int:
    from augment import open_dataset

    n = 0
    with open_dataset(path) as ds:
        for b in ds.batches(batch_size, fields=fields):
            n += len(b["index"])
            del b
    return n


def items(path: Path, fields: tuple[str, ...]) -> int:
    from augment import open_dataset

    with open_dataset(path) as ds:
        sel = ds.with_fields(fields)
        for i in range(len(sel)):
            sel[i]
    return len(sel)


def measure(path: Path, batch_sizes: list[int], repeat: int) -> dict:
    import h5py

    from augment.dataset import load

    with h5py.File(path, "r") as f:
        n, shard_size = int(f.attrs["n_rolls"]), int(f.attrs["shard_size"])
    out: dict = {"rolls": n, "shard_size": shard_size, "batch_sizes": batch_sizes,
                 "load_rolls_per_s": {}, "reader_rolls_per_s": {}, "ratio_to_load": {}}
    for name, fields in FIELD_SETS.items():
        base = n / best_s(lambda f=fields: load(path, fields=f), repeat)
        out["load_rolls_per_s"][name] = round(base, 1)
        rates = {bs: n / best_s(lambda f=fields, b=bs: stream(path, f, b), repeat)
                 for bs in batch_sizes}
        out["reader_rolls_per_s"][name] = {str(bs): round(r, 1) for bs, r in rates.items()}
        out["ratio_to_load"][name] = {str(bs): round(r / base, 3) for bs, r in rates.items()}
    out["getitem_rolls_per_s"] = {
        "calibrated": round(n / best_s(lambda: items(path, ("calibrated",)), repeat), 1)}
    out["peak_mb_calibrated"] = {
        "load": round(peak_mb(lambda: load(path, fields=("calibrated",))), 2),
        "reader": {str(bs): round(peak_mb(lambda b=bs: stream(path, ("calibrated",), b)), 2)
                   for bs in batch_sizes}}
    big = max(batch_sizes)
    out["target_ratio_to_load"] = TARGET_RATIO
    out["target_met"] = all(r[str(big)] >= TARGET_RATIO for r in out["ratio_to_load"].values())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=None,
                    help="a dataset to read (default: generate one)")
    ap.add_argument("--per-class", type=int, default=10)
    ap.add_argument("--objects", nargs="+", default=None,
                    help="objects of the generated dataset (default: the paper's three)")
    ap.add_argument("--shard-size", type=int, default=None,
                    help="rolls per shard of the generated dataset (default: the generator's)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    if min(args.batch_sizes) < 1 or args.repeat < 1:
        ap.error("--batch-sizes and --repeat must be >= 1")
    if args.dataset is not None:
        res = measure(args.dataset, sorted(args.batch_sizes), args.repeat)
        print(json.dumps({"dataset": str(args.dataset), **res}))
        return 0
    from augment.config import build_config
    from augment.generate import generate

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "d.h5"
        kw = {"objects": tuple(args.objects)} if args.objects else {}
        generate(build_config(per_class=args.per_class, **kw), out, workers=args.workers,
                 progress=False, shard_size=args.shard_size)
        res = measure(out, sorted(args.batch_sizes), args.repeat)
    print(json.dumps({"dataset": "generated", **res}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
