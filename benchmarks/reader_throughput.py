"""Rolls a second read by the streaming reader (``augment.open_dataset(...).batches``) against
``augment.dataset.load`` of the same fields, which reads everything at once (issue 12: datasets
at scale): for a few batch sizes and three field sets (the stored ``raw_counts`` alone; the
derived ``calibrated``; all four decoded poses), each time from opening the file (both verify
every shard first) to the last batch, best of ``--repeat``. Also rolls a second through
``ds[i]`` one roll at a time (a torch-style map dataset).

Memory, for ``calibrated``: each way (``load``; the reader at each batch size) runs once in a
child process of its own (this script's ``--child`` mode), which reads its peak resident set
size (``getrusage(RUSAGE_SELF).ru_maxrss``) after its imports (the baseline) and again after the
work: ``peak_rss_mb_calibrated`` is that peak, ``rss_over_baseline_mb_calibrated`` the peak less
the baseline (what the work added, HDF5's C buffers and numpy's arrays alike), and
``baseline_rss_mb_calibrated`` the baseline. (Resident memory, not traced Python allocations:
tracemalloc does not see HDF5's own buffers.) The child is started through ``/bin/sh``, which
forks it, so its ``ru_maxrss`` does not start at this process's peak: a process ``exec``'d
straight from this one would inherit that high-water mark.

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
import resource
import subprocess
import sys
import tempfile
import time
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


def child(way: str, path: Path, fields: tuple[str, ...], batch_size: int) -> dict:
    """``--child`` mode: the imports (the baseline), then one read, in this process; its peak
    resident set size before and after the read, in KiB (``ru_maxrss`` is KiB on Linux)."""
    import h5py  # noqa: F401  (everything the read imports, before the baseline)
    import numpy  # noqa: F401

    import augment  # noqa: F401
    from augment.dataset import load

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if way == "load":
        load(path, fields=fields)
    else:
        stream(path, fields, batch_size)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"baseline_kib": base, "peak_kib": peak}


def rss_mb(way: str, path: Path, fields: tuple[str, ...], batch_size: int = 0) -> dict:
    """Peak RSS of one read in a child process of its own, and its baseline after imports (MB).
    ``sh`` forks the child (``; exit $?`` keeps it from exec'ing in place): a fresh process
    whose ``ru_maxrss`` starts at the shell's, not at this process's high-water mark."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", way, "--dataset", str(path),
           "--fields", *fields, "--batch-sizes", str(max(batch_size, 1))]
    res = subprocess.run(["/bin/sh", "-c", '"$0" "$@"; exit $?', *cmd], capture_output=True,
                         text=True)
    if res.returncode != 0:
        raise RuntimeError(f"--child {way} failed: {res.stderr.strip()}")
    kib = json.loads(res.stdout.strip().splitlines()[-1])
    peak, base = kib["peak_kib"] / 1024, kib["baseline_kib"] / 1024
    return {"peak": round(peak, 1), "over_baseline": round(peak - base, 1),
            "baseline": round(base, 1)}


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
    cal = ("calibrated",)
    rss = {"load": rss_mb("load", path, cal),
           "reader": {str(bs): rss_mb("reader", path, cal, bs) for bs in batch_sizes}}
    for key, part in (("peak_rss_mb_calibrated", "peak"),
                      ("rss_over_baseline_mb_calibrated", "over_baseline"),
                      ("baseline_rss_mb_calibrated", "baseline")):
        out[key] = {"load": rss["load"][part],
                    "reader": {bs: r[part] for bs, r in rss["reader"].items()}}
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
    ap.add_argument("--child", choices=("load", "reader"), default=None,
                    help=argparse.SUPPRESS)  # one read of --dataset, for its peak RSS
    ap.add_argument("--fields", nargs="+", default=["calibrated"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        if args.dataset is None:
            ap.error("--child needs --dataset")
        print(json.dumps(child(args.child, args.dataset, tuple(args.fields),
                               args.batch_sizes[0])))
        return 0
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
