"""One roll, one shard: the simulation behind a dataset's rows and the writing of its shards.

A roll follows from (seed, index) and the config alone (:func:`simulate_roll`, the same
functions as ``etroll roll``). A shard is written roll by roll under a temporary name, fsynced
and renamed into place (:func:`simulate_shard_to_file` in a local worker; :func:`write_shard`
in the driver for rolls computed elsewhere, :func:`compute_shard` on a Ray node). A shard
stopped part-way keeps the rolls it had written as a *part* (:func:`keep_part`), from which
the next run continues.
"""

from __future__ import annotations

import signal
import socket
from collections.abc import Callable, Iterator
from pathlib import Path

import h5py
import numpy as np

import common.jobs
from augment.config import SAMPLED, AugmentConfig, roll_sensor, sample_roll
from augment.errors import CodeMismatchError, ShardAborted
from augment.layout import (
    ROLL_FIELDS,
    SHARD_FORMAT,
    field_attrs,
    field_shape,
    pack,
    shard_name,
    to_counts,
)

STATUS_OK, STATUS_FAILED, STATUS_TRUNCATED = 0, 1, 2


def simulate_roll(cfg: AugmentConfig, index: int, samples: int, on_tick=None,
                  on_finish=None) -> dict[str, np.ndarray]:
    """Roll ``index`` of the dataset: every array padded to ``samples`` rows. The roll runs and
    is sensed by the same functions as ``etroll roll`` (twin.roll.run_roll, twin.taxels.
    sense_roll), from the same random streams (twin.seeds.roll_streams); ``on_tick`` and
    ``on_finish`` are run_roll's frame hooks (snapshots: :func:`write_snapshots`)."""
    from twin.procedure import ProcedureError
    from twin.roll import run_roll
    from twin.taxels import sense_roll

    s = sample_roll(cfg, index)
    v = s.values
    array, calibration = roll_sensor(cfg, s)  # the dataset's unit (or calibrated strip), varied
    out = empty_roll(samples, array.holes_m.size)
    out["label"] = np.int16(s.label)
    for name, _ in SAMPLED:
        out[name] = np.float64(v[name])
    out["taxel_gain"] = array.gains
    out["taxel_baseline_pa"] = array.baselines_pa
    out["taxel_hole_m"] = array.holes_m
    try:
        roll = run_roll(s.roll_config(cfg), on_tick=on_tick, on_finish=on_finish)
    except ProcedureError:
        out["status"] = np.int8(STATUS_FAILED)
        return out
    tr = sense_roll(roll, array, calibration)
    n = min(roll.samples, samples)
    out["status"] = np.int8(STATUS_OK if roll.samples <= samples else STATUS_TRUNCATED)
    out["length"] = np.int32(n)
    out["raw_counts"][:n] = to_counts(tr.raw_pa[:n], array.params.quantum_pa)
    out["phase"][:n] = roll.phase[:n]
    out["theta"][:n] = roll.theta_rad[:n]
    out["palm_width"][:n] = roll.palm_width_m[:n]
    out["object_pos"][:n] = roll.object_pos_m[:n]
    out["object_quat"][:n] = roll.object_quat_xyzw[:n]
    summ = roll.summary()
    out["duration_s"] = np.float64(roll.duration_s)
    out["rotation_deg"] = np.float64(summ["rotation_deg"])
    out["max_slip_mm"] = np.float64(summ["max_slip_mm"])
    out["object_mass_kg"] = np.float64(roll.object_mass_kg)
    return out


def empty_roll(samples: int, n_taxels: int) -> dict[str, np.ndarray]:
    """One roll's arrays filled with their fill values (see augment.layout.ROLL_FIELDS)."""
    return {f.name: np.full(field_shape(f, 1, samples, n_taxels)[1:], f.logical_fill,
                            dtype=f.logical_dtype) for f in ROLL_FIELDS}


#: The packages a roll's arrays follow from: a cluster node must run the driver's code of these.
SIM_PACKAGES = ("augment", "common", "twin", "urdf")


def compute_shard(cfg_dict: dict, start: int, stop: int, samples: int,
                  code: str | None = None) -> dict[str, np.ndarray]:
    """Rolls ``start``..``stop``-1 stacked, returned to the driver (the Ray backend, whose
    workers may not share the driver's disk). Arguments are plain data. ``code``: the driver's
    :func:`common.code.code_digest` of :data:`SIM_PACKAGES`; a worker whose own differs refuses
    (:class:`CodeMismatchError`) instead of computing other rolls under the dataset's digest."""
    if code is not None:
        from common.code import code_digest

        mine = code_digest(SIM_PACKAGES)
        if mine != code:
            raise CodeMismatchError(
                f"node {socket.gethostname()} runs other etroll code (digest {mine}, the "
                f"driver's {code}): install the driver's commit on every node")
    cfg = AugmentConfig.from_dict(cfg_dict)
    rolls = [simulate_roll(cfg, i, samples) for i in range(start, stop)]
    return {k: np.stack([r[k] for r in rolls]) for k in rolls[0]}


_PACKED = {fld.name: fld for fld in ROLL_FIELDS if fld.packed}


def stored_row(row: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A roll's arrays as a shard stores them (poses packed, :func:`augment.layout.pack`)."""
    return {name: pack(_PACKED[name], v) if name in _PACKED else v for name, v in row.items()}


def _part_rows(part: Path, count: int) -> Iterator[dict[str, np.ndarray]]:
    """The ``count`` stored rows of the part (or open shard) ``part``, one by one."""
    with h5py.File(part, "r") as g:
        yield from _part_rows_of(g, count)


def _shard_writer(path: Path, digest: str, start: int, stop: int, samples: int,
                  rows: Callable[[], Iterator[dict[str, np.ndarray]]],
                  on_abort: Callable[[h5py.File, int], None] | None = None) -> None:
    """Write a shard roll by roll (``rows``: stored rows, :func:`stored_row`; memory: one
    roll, whatever the shard size) under a temporary name, fsync, rename into place. If the
    rows stop with an exception (an interrupt, a failed roll), ``on_abort(file, written)`` runs
    on the open temporary file before it is removed (:func:`keep_part`)."""
    from common.files import write_hdf5_atomically

    def fill(f: h5py.File) -> None:
        f.attrs["format"] = SHARD_FORMAT
        f.attrs["digest"] = digest
        f.attrs["start"] = start
        f.attrs["stop"] = stop
        n = stop - start
        dsets = {}
        for fld in ROLL_FIELDS:
            shape = field_shape(fld, n, samples)
            kw: dict = {}
            if len(shape) >= 2:
                kw = dict(chunks=(1, *shape[1:]), compression="gzip", compression_opts=4,
                          shuffle=True)
            dsets[fld.name] = f.create_dataset(fld.name, shape=shape, dtype=fld.dtype,
                                               fillvalue=fld.fill, **kw)
            field_attrs(dsets[fld.name], fld)
        written = 0
        try:
            for row in rows():
                for name, ds in dsets.items():
                    ds[written] = row[name]
                written += 1
        except BaseException:
            if on_abort is not None:
                on_abort(f, written)
            raise
        f.attrs["complete"] = True

    # HDF5 1.10's object headers and chunk indexes: a shard's metadata ~16 KB instead of ~42
    # (benchmarks/dataset_bytes.py); read by HDF5 >= 1.10 (2016), h5py, h5dump, MATLAB R2021a+
    write_hdf5_atomically(path, fill, libver=("v110", "latest"))


def write_shard(path: Path, arrays: dict[str, np.ndarray], digest: str, start: int,
                stop: int, part: tuple[int, Path] | None = None) -> None:
    """Write a shard computed elsewhere (stacked arrays of its rolls from ``part``'s stop on,
    after the part's own rows; no part: from ``start``)."""
    samples = arrays["raw_counts"].shape[1]
    have = part[0] - start if part else 0

    def rows() -> Iterator[dict[str, np.ndarray]]:
        if part:
            yield from _part_rows(part[1], have)
        for j in range(stop - start - have):
            yield stored_row({k: v[j] for k, v in arrays.items()})

    _shard_writer(path, digest, start, stop, samples, rows)


def keep_part(path: Path, digest: str, start: int, samples: int, have: int,
              older: Path | None) -> Callable[[h5py.File, int], None]:
    """The ``on_abort`` of a shard's writer: the rows it had written, if more than the ``have``
    of its ``older`` part, are kept as a part (``shard-<start>-<start + rows>-<digest>.h5``,
    written atomically, then the older part removed). Signals are ignored meanwhile: a second
    Ctrl-C does not lose the part."""

    def keep(f: h5py.File, written: int) -> None:
        if written <= have:
            return
        common.jobs.ignore_signals()
        part = path.with_name(shard_name(digest, start, start + written))
        _shard_writer(part, digest, start, start + written, samples,
                      lambda: _part_rows_of(f, written))
        if older is not None and older != part:
            older.unlink(missing_ok=True)

    return keep


def _part_rows_of(f: h5py.File, count: int) -> Iterator[dict[str, np.ndarray]]:
    for r in range(count):
        yield {fld.name: f[fld.name][r] for fld in ROLL_FIELDS}


# A pool worker's state: the queue it reports finished rolls to, and whether it was told to stop.
_WORKER: dict = {"queue": None, "stop": False}


def worker_init(progress_queue, driver_pid: int) -> None:
    """Pool worker start-up: SIGINT is the driver's to handle (it stops the pool); SIGTERM makes
    the worker stop after its current roll and refuse any further shard. A worker whose driver
    died (SIGKILL) exits within a second instead of waiting for work for ever."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_sigterm)
    _WORKER["queue"] = progress_queue
    common.jobs.watch_driver(driver_pid)


def _worker_sigterm(signum, frame) -> None:
    _WORKER["stop"] = True


def _report_to_queue(start: int) -> None:
    q = _WORKER["queue"]
    if q is not None:
        q.put(start)


def simulate_shard_to_file(cfg_dict: dict, path: str, digest: str, start: int, stop: int,
                           samples: int, part: tuple[int, str] | None = None,
                           report: Callable[[int], None] | None = None) -> int:
    """Simulate rolls ``start``..``stop``-1 and write their shard directly (local workers:
    nothing but one message per finished roll travels back to the driver, through ``report``
    or, in a pool worker, its progress queue). ``part``: ``(stop', path)`` of the part an
    interrupted run left, whose rows are copied and not simulated again. Stopped (SIGTERM in a
    worker, Ctrl-C inline, a failed roll), the rolls written so far are kept as a part
    (:func:`keep_part`). Returns the roll count."""
    report = report or _report_to_queue
    if _WORKER["stop"]:
        raise ShardAborted(f"rolls {start}-{stop - 1} not started")
    cfg = AugmentConfig.from_dict(cfg_dict)
    have, older = (part[0] - start, Path(part[1])) if part else (0, None)

    def rows() -> Iterator[dict[str, np.ndarray]]:
        if older is not None:
            yield from _part_rows(older, have)
        for i in range(start + have, stop):
            if _WORKER["stop"]:
                raise ShardAborted(f"rolls {start}-{stop - 1} stopped at roll {i}")
            yield stored_row(simulate_roll(cfg, i, samples))
            report(start)  # roll i is written

    _shard_writer(Path(path), digest, start, stop, samples, rows,
                  on_abort=keep_part(Path(path), digest, start, samples, have, older))
    return stop - start
