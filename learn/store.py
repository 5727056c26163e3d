"""Table II features computed once per dataset and stored beside it (``etroll features``).

``rolls.h5`` gets a directory ``rolls.h5.features/`` with one HDF5 file per dataset shard::

    features-<start>-<stop>-<dataset digest>-<options digest>.h5

holding, for rolls ``start``..``stop``-1, the feature rows that ``etroll classify`` would
compute for the same options (``features``, (n, F) float64, NaN for a roll without a trace),
the detector's peak counts per channel (``peak_counts``, (n, channels) int16, -1 without a
trace), ``label``, ``status`` and ``feature_names``. The options digest covers everything the
rows depend on: the :class:`learn.features.PeakFeatures` parameters (method, peaks per
channel, channels, sample rate, thresholds), the analysis window, the moving-average length and
the feature code itself (:func:`code_digest`: the sources that turn stored counts into rows and
the numpy and scipy versions), so a name can only match rows computed the same way from the
same dataset. A file is written under a temporary name, fsynced and renamed (whole or absent);
a rerun computes only the shards whose file is missing or does not verify.

Layout and use: docs/dataset.md, "Features (``etroll features``)".
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

import common.jobs
from common.files import open_hdf5
from learn.features import PeakFeatures

FEATURES_FORMAT = "etroll-features-shard"
FEATURES_VERSION = 1
#: no peak count: a roll without a trace (failed)
NO_COUNT = np.int16(-1)

_NAME_RE = re.compile(r"^features-(\d+)-(\d+)-([0-9a-f]+)-([0-9a-f]+)\.h5$")


class FeaturesError(ValueError):
    """A refusal the user must act on (not a dataset, incomplete, an unusable output)."""


class Interrupted(common.jobs.Interrupted):
    """SIGINT or SIGTERM stopped the run; the finished files are kept."""

    def __init__(self, signum: int, stored: int, total: int, where: Path) -> None:
        super().__init__(signum, stored, total, where)
        self.stored, self.total, self.where = stored, total, where

    def __str__(self) -> str:
        return (f"{self.what_stopped}: {self.stored} of {self.total} shards' features stored "
                f"in {self.where}; rerun the same command to resume")


# ------------------------------------------------------------------ names and options
def features_dir(dataset: str | os.PathLike[str]) -> Path:
    """The directory of a dataset's stored features: ``<dataset>.features`` beside it."""
    p = Path(dataset)
    return p.with_name(p.name + ".features")


def features_name(dataset_digest: str, start: int, stop: int, options_digest: str) -> str:
    """The file name of the features of rolls ``start``..``stop``-1."""
    return f"features-{start:09d}-{stop:09d}-{dataset_digest}-{options_digest}.h5"


def peak_features_for(rate_hz: float, used_channels: tuple[int, ...], method: str = "paper",
                      window: str = "full") -> PeakFeatures:
    """The feature step ``etroll classify`` uses for a dataset sampled at ``rate_hz`` with
    ``used_channels``: one peak per channel for the single-roll window, two otherwise."""
    return PeakFeatures(fs=float(rate_hz), channels=tuple(int(c) for c in used_channels),
                        method=method, n_peaks=1 if window == "single" else 2)


#: The modules a stored feature row follows from (besides numpy's and scipy's versions: the
#: filter and the peak search are theirs): the calibration on read (augment.layout.derive),
#: the filter and window (learn.data), the moving average (twin.sensor), the features
#: (learn.features) and this module's per-roll function.
FEATURE_MODULES = ("augment.layout", "learn.data", "learn.features", "learn.store",
                   "twin.sensor")


@functools.cache
def code_digest() -> str:
    """The digest of the code that turns a dataset's stored counts into feature rows
    (:data:`FEATURE_MODULES`, :func:`common.code.modules_digest`)."""
    import scipy

    from common.code import modules_digest

    return modules_digest(FEATURE_MODULES, f"numpy {np.__version__} scipy {scipy.__version__}")


def feature_options(feats: PeakFeatures, window: str) -> dict[str, Any]:
    """Everything a stored feature row depends on besides the dataset (JSON-ready)."""
    from learn.data import FILTER_SAMPLES, WINDOWS

    if window not in WINDOWS:
        raise FeaturesError(f"window must be one of {WINDOWS}, got {window!r}")
    params = feats.get_params()
    params["channels"] = [int(c) for c in params["channels"]]
    return {"peak_features": params, "window": window, "filter_samples": FILTER_SAMPLES,
            "code": code_digest(), "features_version": FEATURES_VERSION}


def options_digest(options: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(options, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------ one roll, one shard
def roll_features(counts: np.ndarray, length: int, phase: np.ndarray, quantum_pa: float,
                  slope: np.ndarray, intercept: np.ndarray, phase_names: list[str],
                  feats: PeakFeatures, window: str) -> tuple[np.ndarray, np.ndarray]:
    """The feature row (F,) and peak counts (channels,) of one roll from its stored
    ``raw_counts`` (S, C): calibrated as :func:`augment.dataset.load` does, filtered and
    windowed by :func:`learn.data.filtered_traces`, then ``feats.transform`` and
    :func:`learn.features.peak_counts`: the classify pipeline's own steps, so the row is the
    pipeline's bit for bit."""
    from augment.layout import derive
    from learn.data import filtered_traces
    from learn.features import peak_counts

    cal = derive({"raw_counts": counts[None]}, ("calibrated",), quantum_pa, slope,
                 intercept)["calibrated"]
    X = filtered_traces(cal, np.array([length]), phase[None], phase_names, window)
    return (feats.transform(X)[0],
            peak_counts(X, feats.fs, feats.method, tuple(feats.channels))[0])


@dataclass(frozen=True)
class _Task:
    """One features file to compute: plain data (a worker may be a fresh interpreter)."""

    dataset: str
    shard: str
    out: str
    dataset_digest: str
    start: int
    stop: int
    options: dict


def compute_shard_file(task: _Task, report: Callable[[], None] | None = None) -> int:
    """Compute the features of one dataset shard, roll by roll (memory: one roll's trace), and
    write its features file atomically. Returns the roll count."""
    from common import __version__
    from common.files import write_hdf5_atomically
    from learn.features import feature_names

    opts = task.options
    feats = PeakFeatures(**{**opts["peak_features"],
                            "channels": tuple(opts["peak_features"]["channels"])})
    with h5py.File(task.dataset, "r") as m:
        quantum = float(m.attrs["quantum_pa"])
        slope, intercept = m["calibration/slope"][()], m["calibration/intercept"][()]
        phase_names = json.loads(m.attrs["phase_names"])
    names = feature_names(tuple(feats.channels), feats.n_peaks)
    n = task.stop - task.start
    F = np.full((n, len(names)), np.nan)
    counts = np.full((n, len(feats.channels)), NO_COUNT, dtype=np.int16)
    with h5py.File(task.shard, "r") as g:
        status, length, label = g["status"][:], g["length"][:], g["label"][:]
        raw, phase = g["raw_counts"], g["phase"]
        for j in range(n):
            if status[j] in (0, 2) and length[j] > 0:  # ok or truncated: it has a trace
                F[j], counts[j] = roll_features(raw[j], int(length[j]), phase[j], quantum,
                                                slope, intercept, phase_names, feats,
                                                opts["window"])
            if report is not None:
                report()

    def fill(f: h5py.File) -> None:
        f.attrs["format"] = FEATURES_FORMAT
        f.attrs["version"] = FEATURES_VERSION
        f.attrs["dataset_digest"] = task.dataset_digest
        f.attrs["options_digest"] = options_digest(opts)
        f.attrs["options"] = json.dumps(opts, sort_keys=True)
        f.attrs["start"], f.attrs["stop"] = task.start, task.stop
        f.attrs["package_version"] = __version__
        f["features"] = F
        f["features"].attrs["unit"] = "see feature_names: N, s, s, %"
        f["peak_counts"] = counts
        f["label"], f["status"] = label, status
        f["feature_names"] = np.array(names, dtype=h5py.string_dtype())
        f.attrs["complete"] = True

    write_hdf5_atomically(task.out, fill, libver=("v110", "latest"))
    return n


def verify_features(path: Path, dataset_digest: str, opts_digest: str, start: int,
                    stop: int) -> str | None:
    """Why the file at ``path`` is not the features of rolls ``start``..``stop``-1 of dataset
    ``dataset_digest`` for the options ``opts_digest`` (None: it is, complete)."""
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FEATURES_FORMAT:
                return "is not an E-TRoll features file"
            if int(f.attrs.get("version", -1)) != FEATURES_VERSION:
                return f"has features format version {f.attrs.get('version')}"
            if f.attrs.get("dataset_digest") != dataset_digest:
                return "belongs to another dataset"
            if f.attrs.get("options_digest") != opts_digest:
                return "was computed with other options"
            if (int(f.attrs.get("start", -1)), int(f.attrs.get("stop", -1))) != (start, stop):
                return "holds other rolls"
            if not f.attrs.get("complete"):
                return "is incomplete"
            if f["features"].shape[0] != stop - start or f["status"].shape[0] != stop - start:
                return "has the wrong number of rows"
    except (OSError, KeyError) as err:
        return f"is unreadable ({type(err).__name__})"
    return None


# ------------------------------------------------------------------ the dataset side
@dataclass(frozen=True)
class _Dataset:
    path: Path
    digest: str
    n: int
    size: int
    rate_hz: float
    used_channels: tuple[int, ...]
    label_names: list[str]

    def spans(self) -> Iterator[tuple[int, int, int]]:
        from augment.layout import n_shards, shard_span

        for k in range(n_shards(self.n, self.size)):
            yield (k, *shard_span(k, self.n, self.size))


def _dataset(path: str | os.PathLike[str]) -> _Dataset:
    """A dataset's identity from its master file; FeaturesError (one line) if it is not one."""
    from augment.layout import DATASET_FORMAT, DATASET_VERSION

    p = Path(path)
    with open_hdf5(p, FeaturesError) as f:
        kind = f.attrs.get("format")
        if kind != DATASET_FORMAT:
            what = "a roll file" if kind == "etroll-roll" else "not an E-TRoll dataset"
            raise FeaturesError(f"{p}: {what}; features are stored for etroll augment "
                                "datasets")
        if int(f.attrs.get("version", -1)) != DATASET_VERSION:
            raise FeaturesError(f"{p}: dataset format version {f.attrs.get('version')}, "
                                f"this etroll reads version {DATASET_VERSION}; regenerate "
                                "it with etroll augment")
        return _Dataset(p, str(f.attrs["digest"]), int(f.attrs["n_rolls"]),
                        int(f.attrs["shard_size"]), float(f.attrs["rate_hz"]),
                        tuple(int(c) for c in f.attrs["used_channels"]),
                        [x.decode() if isinstance(x, bytes) else str(x)
                         for x in f["label_names"][:]])


def _options(ds: _Dataset, method: str, window: str) -> tuple[PeakFeatures, dict, str]:
    from learn.features import METHODS

    if method not in METHODS:
        raise FeaturesError(f"unknown peak method {method!r}; choose from {', '.join(METHODS)}")
    feats = peak_features_for(ds.rate_hz, ds.used_channels, method, window)
    opts = feature_options(feats, window)
    return feats, opts, options_digest(opts)


def _present(ds: _Dataset, where: Path, opts_digest: str) -> dict[int, Path]:
    """The verified features files of ``ds`` for ``opts_digest`` in ``where``, by shard."""
    found: dict[int, Path] = {}
    spans = {start: (k, stop) for k, start, stop in ds.spans()}
    try:
        entries = list(os.scandir(where))
    except (FileNotFoundError, NotADirectoryError):
        return found
    for entry in entries:
        m = _NAME_RE.match(entry.name)
        if not m or m.group(3) != ds.digest or m.group(4) != opts_digest:
            continue
        start, stop = int(m.group(1)), int(m.group(2))
        if spans.get(start, (None, None))[1] != stop:
            continue
        if verify_features(Path(entry.path), ds.digest, opts_digest, start, stop) is None:
            found[spans[start][0]] = Path(entry.path)
    return found


def _check_dir(where: Path, names: list[str]) -> None:
    """The features directory may be created or written: not a symlink, a device or a file;
    its parent (or it) writable. Nothing is created."""
    from common.files import OutputError, check_output_dir

    if where.is_symlink():
        raise FeaturesError(f"{where} is a symlink; refusing to write features through it "
                            "(remove it, or move the dataset)")
    if where.exists() and not where.is_dir():
        raise FeaturesError(f"{where} exists and is not a directory (a file, device or fifo); "
                            "refusing to replace it")
    try:
        check_output_dir(where, names)
    except OutputError as e:
        raise FeaturesError(str(e)) from None


def _exclusive(where: Path):
    """One ``etroll features`` at a time per directory (:func:`common.jobs.exclusive_lock`; the
    lock file ``.lock`` stays in the directory)."""
    return common.jobs.exclusive_lock(
        where / ".lock", lambda pid: FeaturesError(
            f"another etroll features (pid {pid}) is writing {where}; wait for it"))


# ------------------------------------------------------------------ the pool
def _worker_init(driver_pid: int) -> None:
    """Pool worker start-up: SIGINT and SIGTERM are the driver's (a worker finishes its file);
    a worker whose driver died (SIGKILL) exits within a second instead of waiting for ever."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    common.jobs.watch_driver(driver_pid)


def _run_pool(tasks: list[_Task], workers: int, on_done: Callable[[_Task], None]) -> None:
    """At most two files per worker in flight (the driver holds nothing but their names); a
    stopped pool lets its running files finish, whole (:func:`common.pool.run_pool`)."""
    from common.pool import process_context, run_pool

    ctx = process_context(["learn.store", "learn.data", "augment.layout", "common.files"])
    run_pool(compute_shard_file, tasks, lambda task: (task,), workers, ctx,
             lambda task, _result: on_done(task), initializer=_worker_init,
             initargs=(os.getpid(),),
             broken=lambda: FeaturesError("a worker process died; the finished files are kept: "
                                          "rerun the same command to resume"))


def _bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="roll", desc="features", smoothing=0.1,
                dynamic_ncols=True, disable=not enabled)


def compute_features(dataset: str | os.PathLike[str], workers: int | None = None,
                     method: str = "paper", window: str = "full",
                     progress: bool = True) -> dict[str, Any]:
    """Compute (or complete) the stored features of every roll of ``dataset`` for the options
    ``method`` and ``window``, one file per dataset shard in :func:`features_dir`, on
    ``workers`` processes (default: all cores). Only the shards without a verified file are
    computed. Returns a summary. Raises :class:`FeaturesError` (one line, nothing written) and
    :class:`Interrupted` after SIGINT or SIGTERM (the finished files kept)."""
    from augment.dataset import info
    from augment.layout import DatasetError, shard_files

    ds = _dataset(dataset)
    feats, opts, od = _options(ds, method, window)
    where = features_dir(ds.path)
    present = _present(ds, where, od) if where.is_dir() and not where.is_symlink() else {}
    todo = [(k, s, e) for k, s, e in ds.spans() if k not in present]
    _check_dir(where, [features_name(ds.digest, s, e, od) for _, s, e in todo])
    try:
        summary = info(ds.path)  # every shard verified (digest, range, complete)
    except DatasetError as e:
        raise FeaturesError(str(e)) from None
    if not summary["complete"]:
        raise FeaturesError(f"{ds.path}: incomplete dataset ({summary.get('missing')}); "
                            "features are stored for complete datasets only")
    workers = max(1, min(workers or os.cpu_count() or 1, max(1, len(todo))))
    with h5py.File(ds.path, "r") as f:  # the shard directory the master names
        shards = shard_files(ds.path.parent / str(f.attrs["shards"]), ds.digest, ds.n, ds.size)
    where.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    with _exclusive(where):
        for stale in where.glob(".features-*.tmp"):
            stale.unlink(missing_ok=True)
        present = _present(ds, where, od)  # another run may have finished some meanwhile
        tasks = [_Task(str(ds.path), str(shards[k]), str(where / features_name(ds.digest, s, e,
                                                                                od)),
                       ds.digest, s, e, opts) for k, s, e in ds.spans() if k not in present]
        reused = sum(e - s for k, s, e in ds.spans() if k in present)
        bar = _bar(ds.n, reused, progress and bool(tasks))
        done: list[_Task] = []
        main = threading.current_thread() is threading.main_thread()
        saved = signal.signal(signal.SIGTERM, common.jobs.raise_sigterm) if main else None
        try:
            if workers == 1:
                for task in tasks:
                    compute_shard_file(task, report=lambda: bar.update(1))
                    done.append(task)
            else:
                def on_done(task: _Task) -> None:
                    done.append(task)
                    bar.update(task.stop - task.start)

                _run_pool(tasks, workers, on_done)
        except KeyboardInterrupt as e:
            bar.close()
            signum = Interrupted.signal_of(e)
            stored = len(_present(ds, where, od))
            raise Interrupted(signum, stored, len(list(ds.spans())), where) from None
        except (OSError, KeyError) as e:  # a shard unreadable, the disk full, ...
            raise FeaturesError(f"{ds.path}: {type(e).__name__}: {e}; the finished files are "
                                "kept: rerun the same command to resume") from None
        finally:
            if main:
                signal.signal(signal.SIGTERM, saved)
        bar.close()
    seconds = time.perf_counter() - t0
    computed = sum(t.stop - t.start for t in done)
    return {"dataset": str(ds.path), "dir": str(where), "rolls": ds.n,
            "shards": len(list(ds.spans())), "computed_shards": len(done),
            "reused_shards": len(present), "computed_rolls": computed, "reused_rolls": reused,
            "workers": workers, "seconds": round(seconds, 3),
            "rolls_per_s": round(computed / seconds, 1) if computed and seconds > 0 else None,
            "method": method, "window": window, "n_features": len(feats.get_feature_names_out()),
            "options_digest": od}


# ------------------------------------------------------------------ reading
def load_stored(dataset: str | os.PathLike[str], method: str = "paper",
                window: str = "full") -> tuple[dict[str, Any] | None, str]:
    """The stored features of a dataset's good rolls (status 0, as :func:`learn.data.
    load_traces` keeps them), if every shard's file is there and verifies for these options:
    ``({"F", "y", "index", "label_names", "peak_counts", "status", "rate_hz", "used_channels",
    "peak_features", "dir"}, "")``; otherwise ``(None, why)``. Reads only the features files (n x F
    floats), never a trace. Raises :class:`FeaturesError` if ``dataset`` is not a dataset."""
    ds = _dataset(dataset)
    feats, _opts, od = _options(ds, method, window)
    where = features_dir(ds.path)
    if not where.is_dir():
        return None, f"no {where.name}"
    present = _present(ds, where, od)
    total = len(list(ds.spans()))
    if len(present) < total:
        return None, (f"{where.name} holds none for these options" if not present else
                      f"{where.name} holds {len(present)} of {total} shards for these options")
    rows, counts, labels, status = [], [], [], []
    for k in sorted(present):
        with h5py.File(present[k], "r") as f:
            rows.append(f["features"][()])
            counts.append(f["peak_counts"][()])
            labels.append(f["label"][()])
            status.append(f["status"][()])
    F, C = np.concatenate(rows), np.concatenate(counts)
    status_all, label_all = np.concatenate(status), np.concatenate(labels)
    ok = np.flatnonzero(status_all == 0)
    return {"F": F[ok], "y": label_all[ok].astype(int), "index": ok,
            "label_names": ds.label_names, "peak_counts": C[ok], "status": status_all,
            "rate_hz": ds.rate_hz, "used_channels": ds.used_channels, "peak_features": feats,
            "dir": str(where)}, ""


def stored_traces(dataset: str | os.PathLike[str], rolls: list[int],
                  window: str = "full") -> np.ndarray:
    """The filtered traces of only the rolls ``rolls`` of a dataset, as :func:`learn.data.
    load_traces` gives them: (len(rolls), S, C) float64 (read roll by roll from their shards)."""
    from augment.dataset import stored_roll
    from learn.data import filtered_traces

    out = []
    for i in rolls:
        r = stored_roll(dataset, int(i), fields=("calibrated", "length", "phase"))
        out.append(filtered_traces(r["calibrated"][None], np.array([r["length"]]),
                                   r["phase"][None], r["phase_names"], window)[0])
    return np.stack(out)

