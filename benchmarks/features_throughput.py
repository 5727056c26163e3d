"""Features once (issue 12): `etroll features` throughput with one and with all workers, and
`etroll classify` from the stored features against from the traces (time, peak memory, equal
results), each command in a fresh process.

    python benchmarks/features_throughput.py [--per-class 100] [--dataset D.h5] [--workers N]
                                             [--replicate K]

A dataset of 3 x per-class Table I rolls is generated first (or --dataset is copied: its
master and shards). Peak memory is the largest resident set of any process of the command
(driver and pool workers), from getrusage(RUSAGE_CHILDREN) in a fresh wrapper process per run.

Target: classify from stored features gives the results of classify from the traces, in less
time and less peak memory (it reads no trace).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

TARGET = "equal results, less time and less peak memory than classify from the traces"


def measure(*args: str, env: dict | None = None) -> tuple[float, float, str]:
    """(wall s, peak RSS MB of any process of the command, its stdout) of `etroll ARGS`."""
    code = ("import resource, subprocess, sys; "
            "r = subprocess.run(sys.argv[1:], check=True, capture_output=True, text=True); "
            "sys.stdout.write(r.stdout); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", code, sys.executable, "-m", "etroll", *args],
                         capture_output=True, text=True, check=True, env=env)
    wall = time.perf_counter() - t0
    *out, rss = res.stdout.rstrip("\n").split("\n")
    return wall, int(rss) / 1024.0, "\n".join(out)


def copy_dataset(src: Path, dst: Path) -> Path:
    shutil.copy2(src, dst / src.name)
    with h5py.File(src, "r") as f:
        shards = str(f.attrs["shards"])
    shutil.copytree(src.parent / shards, dst / shards)
    return dst / src.name


def replicate(src: Path, times: int, dst: Path) -> Path:
    """A dataset of ``times`` x the rolls of ``src``: its shards copied under a master of the
    same config with ``times`` x per_class (the copies' identity attributes rewritten). The
    same traces again: for throughput and memory only (cross-validation then sees
    duplicates)."""
    from augment.config import AugmentConfig
    from augment.layout import shard_dir, shard_files, shard_name, shard_span, write_master

    with h5py.File(src, "r") as f:
        cfg0 = json.loads(f.attrs["config"])
        n0, size, digest0 = int(f.attrs["n_rolls"]), int(f.attrs["shard_size"]), \
            str(f.attrs["digest"])
        samples, shards0 = int(f.attrs["samples"]), src.parent / str(f.attrs["shards"])
    if n0 % size:
        raise SystemExit(f"--replicate needs whole shards ({n0} rolls, shards of {size})")
    cfg = AugmentConfig.from_dict({**cfg0, "per_class": cfg0["per_class"] * times})
    files = shard_files(shards0, digest0, n0, size)
    out = dst / "replicated.h5"
    shard_dir(out).mkdir()
    n, k0 = cfg.n_rolls, n0 // size
    for k in range(n // size):
        s, e = shard_span(k, n, size)
        copy = shard_dir(out) / shard_name(cfg.digest(), s, e)
        shutil.copy(files[k % k0], copy)
        with h5py.File(copy, "r+") as g:
            g.attrs["digest"], g.attrs["start"], g.attrs["stop"] = cfg.digest(), s, e
    write_master(out, cfg, size, samples, True, list(range(n // size)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--per-class", type=int, default=100)
    ap.add_argument("--dataset", type=Path, default=None, help="use (a copy of) this dataset")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="'all workers' (default: all cores)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--cv", type=int, default=3)
    ap.add_argument("--replicate", type=int, default=1, metavar="K",
                    help="measure on K copies of the dataset's rolls (throughput and memory at "
                    "K x the size without simulating them)")
    ap.add_argument("--blas-threads", type=int, default=1,
                    help="OPENBLAS_NUM_THREADS / OMP_NUM_THREADS for the classify runs (0: the "
                    "library's default; on a loaded 2-core machine its threads made PCA's SVD "
                    "take seconds, swamping the comparison)")
    args = ap.parse_args()
    env = dict(os.environ)
    if args.blas_threads > 0:
        env.update(OPENBLAS_NUM_THREADS=str(args.blas_threads),
                   OMP_NUM_THREADS=str(args.blas_threads))
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        if args.dataset is not None:
            ds = copy_dataset(args.dataset.resolve(), d)
        else:
            ds = d / "d.h5"
            subprocess.run([sys.executable, "-m", "etroll", "augment", "--per-class",
                            str(args.per_class), "--seed", str(args.seed), "--out", str(ds),
                            "--workers", str(args.workers), "--no-progress"],
                           check=True, capture_output=True)
        if args.replicate > 1:
            ds = replicate(ds, args.replicate, d)
        where = ds.with_name(ds.name + ".features")
        for label, workers in (("1", 1), ("all", args.workers)):
            shutil.rmtree(where, ignore_errors=True)
            wall, rss, text = measure("features", str(ds), "--workers", str(workers), "--json",
                                      "--no-progress")
            s = json.loads(text)
            out["rolls"] = s["rolls"]
            out[f"features_rolls_per_s_{label}"] = s["rolls_per_s"]
            out[f"features_process_s_{label}"] = round(wall, 2)
            out[f"features_peak_rss_mb_{label}"] = round(rss, 1)
        out["workers_all"] = args.workers
        out["features_ms_per_roll_1"] = round(1000.0 / out["features_rolls_per_s_1"], 2)
        out["store_kb_per_roll"] = round(sum(p.stat().st_size for p in where.iterdir())
                                         / 1024.0 / out["rolls"], 2)
        classify = ("classify", str(ds), "--cv", str(args.cv), "--json")
        wall_s, rss_s, text_s = measure(*classify, env=env)
        where.rename(where.with_name(where.name + ".aside"))
        wall_t, rss_t, text_t = measure(*classify, env=env)
        stored, traces = json.loads(text_s), json.loads(text_t)
    sources = (stored.pop("features_source"), traces.pop("features_source"))
    stored.pop("features_dir", None)
    out.update({
        "classify_stored_s": round(wall_s, 2), "classify_traces_s": round(wall_t, 2),
        "classify_stored_peak_rss_mb": round(rss_s, 1),
        "classify_traces_peak_rss_mb": round(rss_t, 1),
        "classify_traces_extra_kb_per_roll": round((rss_t - rss_s) * 1024.0 / out["rolls"], 1),
        "blas_threads": args.blas_threads or "default", "replicated": args.replicate,
        "sources": list(sources), "same_results": stored == traces,
        "best": stored["best"], "best_accuracy": stored["models"][stored["best"]],
        "target_classify_stored": TARGET})
    out["target_met"] = bool(sources == ("stored", "traces") and out["same_results"]
                             and wall_s < wall_t and rss_s < rss_t)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
