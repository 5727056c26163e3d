"""The augmentation generator: rolls from (seed, index), written as shards, joined as one file.

Local workers (a process pool) simulate a shard of consecutive roll indices and write it roll by
roll, reporting each finished roll to the driver through a queue (the progress bar moves per
roll, with rate and ETA); Ray tasks return their shard's arrays and the driver writes them (a
cluster's workers need not share the driver's disk; progress moves per shard). Either way a
shard is written under a temporary name in ``<out>.shards/``, fsynced and renamed into place, so
a crash (SIGKILL included) never leaves a half-written shard. ``<out>`` itself is a small HDF5
file of virtual datasets over the finished shards only, written at the start, rewritten as
shards finish (at most every few seconds, and never more than ~5 % of the time) and at the end;
rerunning the same command skips the finished shards. Nothing is materialised per requested
shard (the to-do list is lazy, the master maps only finished shards) and at most two shards per
worker are in flight, so start-up time and memory do not grow with the number of rolls.

SIGTERM is handled like Ctrl-C: the workers finish their current roll and stop (no temporary
file, semaphore or process is left behind), the master is rewritten over the finished shards
and :class:`Interrupted` is raised; rerun the same command to resume. The Ray backend is
checked and connected before any output file is created; a cluster address on this machine and
a local Ray instance are kept on the loopback interface.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

import common.jobs
from augment.config import SAMPLED, AugmentConfig, roll_sensor, sample_roll
from augment.dataset import (
    DATASET_FORMAT,
    DATASET_VERSION,
    ROLL_FIELDS,
    SHARD_FORMAT,
    field_attrs,
    field_shape,
    kept_spans,
    max_samples,
    n_shards,
    pack,
    part_files,
    shard_dir,
    shard_name,
    shard_span,
    to_counts,
    write_master,
)

STATUS_OK, STATUS_FAILED, STATUS_TRUNCATED = 0, 1, 2
#: The shortest time between two rewrites of the master file during a run, in seconds.
MASTER_INTERVAL_S = 5.0
#: How long a Ray cluster address may take to accept a TCP connection, in seconds.
RAY_CONNECT_TIMEOUT_S = 3.0


class GeneratorError(RuntimeError):
    """A refusal the user must act on (another generator, another dataset at that path)."""


class Interrupted(common.jobs.Interrupted):
    """The run was stopped by SIGINT (Ctrl-C) or SIGTERM; every finished roll is kept (whole
    shards, and the first rolls of unfinished ones as parts)."""

    def __init__(self, signum: int, kept: int, total: int, out: Path) -> None:
        super().__init__(signum, kept, total, out)
        self.kept, self.total, self.out = kept, total, out

    def __str__(self) -> str:
        return (f"{self.what_stopped}: {self.kept} of {self.total} rolls kept in {self.out} "
                "(every roll that finished); rerun the same command to resume")


_SigTerm = common.jobs.SigTerm
_raise_sigterm = common.jobs.raise_sigterm


class ShardAborted(Exception):
    """A worker stopped its shard (SIGTERM); the rolls it had finished are kept as a part, the
    shard's temporary file is removed."""


# ------------------------------------------------------------------ one roll, one shard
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


def _builtin() -> set[str]:
    from urdf.spec import ALL_OBJECTS

    return set(ALL_OBJECTS)


def empty_roll(samples: int, n_taxels: int) -> dict[str, np.ndarray]:
    """One roll's arrays filled with their fill values (see augment.dataset.ROLL_FIELDS)."""
    return {f.name: np.full(field_shape(f, 1, samples, n_taxels)[1:], f.logical_fill,
                            dtype=f.logical_dtype) for f in ROLL_FIELDS}


#: The packages a roll's arrays follow from: a cluster node must run the driver's code of these.
SIM_PACKAGES = ("augment", "common", "twin", "urdf")


class CodeMismatchError(RuntimeError):
    """A worker runs other etroll code than the driver (its rolls would differ silently)."""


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
    """A roll's arrays as a shard stores them (poses packed, :func:`augment.dataset.pack`)."""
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
        _ignore_signals()
        part = path.with_name(shard_name(digest, start, start + written))
        _shard_writer(part, digest, start, start + written, samples,
                      lambda: _part_rows_of(f, written))
        if older is not None and older != part:
            older.unlink(missing_ok=True)

    return keep


def _part_rows_of(f: h5py.File, count: int) -> Iterator[dict[str, np.ndarray]]:
    for r in range(count):
        yield {fld.name: f[fld.name][r] for fld in ROLL_FIELDS}


# ------------------------------------------------------------------ snapshots (--snapshots K)
def snapshot_dir(out: str | os.PathLike[str]) -> Path:
    """Where ``etroll augment --snapshots`` puts a dataset's strips: ``<stem>_snapshots/``
    beside it."""
    out = Path(out)
    return out.with_name(f"{out.stem}_snapshots")


def snapshot_name(index: int) -> str:
    return f"roll_{index:05d}.png"


def stored_roll(path: str | os.PathLike[str], index: int,
                fields: Iterable[str] | None = None) -> dict:
    """Roll ``index`` as the dataset at ``path`` stores it (the fields of
    augment.dataset.ROLL_FIELDS, default all), read from its verified shard, with the
    dataset's ``config``, ``rate_hz``, ``used_channels``, ``phase_names`` and
    ``label_names``. Raises augment.dataset.DatasetError (one line)."""
    import json

    from augment.dataset import (
        DERIVED,
        DatasetError,
        _open,
        _refuse_bad,
        _scan,
        derive,
        split_fields,
        unpack,
    )

    names = [*(f.name for f in ROLL_FIELDS), *DERIVED] if fields is None else list(fields)
    stored, derived = split_fields(names)
    with _open(path) as f:
        n = int(f.attrs["n_rolls"])
        if not 0 <= index < n:
            raise DatasetError(f"{path}: no roll {index}; the dataset has rolls 0-{n - 1}")
        sh = _scan(f, path)
        _refuse_bad(path, sh)
        shard = next(((s, p) for s, e, p in sh.good if s <= index < e), None)
        if shard is None:
            raise DatasetError(f"{path}: roll {index} is in a shard that is not finished; "
                               "rerun the same etroll augment command to resume")
        try:
            with h5py.File(shard[1], "r") as g:
                out = {name: g[name][index - shard[0]] for name in stored}
            for fld in ROLL_FIELDS:
                if fld.packed and fld.name in out:
                    out[fld.name] = unpack(fld, out[fld.name])
        except (OSError, KeyError) as err:
            raise DatasetError(f"{path}: shard {shard[1].name} is unreadable "
                               f"({type(err).__name__}: {err})") from None
        if derived:
            out.update(derive(out, derived, float(f.attrs["quantum_pa"]),
                              f["calibration/slope"][()], f["calibration/intercept"][()]))
            if "raw_counts" not in names:
                del out["raw_counts"]
        out.update(config=json.loads(f.attrs["config"]), rate_hz=float(f.attrs["rate_hz"]),
                   used_channels=tuple(int(c) for c in f.attrs["used_channels"]),
                   phase_names=tuple(json.loads(f.attrs["phase_names"])),
                   label_names=[x.decode() if isinstance(x, bytes) else str(x)
                                for x in f["label_names"][:]],
                   samples=int(f.attrs["samples"]))
    return out


def snapshot_stored_roll(path: str | os.PathLike[str], index: int,
                         strip: str | os.PathLike[str], renderer: str = "auto",
                         width: int = 480, height: int = 360, force: bool = True) -> dict:
    """Run roll ``index`` of the dataset at ``path`` again, with the frame hook, through
    :func:`simulate_roll` (the function that made its stored row, from the dataset's own
    config), write its snapshot strip to ``strip``, and compare the re-run's arrays with the
    stored ones. Returns ``{"index", "matches_stored", "differs", "renderer", "status"}``
    (``differs``: the fields that are not identical; another etroll version, say)."""
    from twin.snapshots import FrameRecorder, write_strip

    stored = stored_roll(path, index)
    cfg = AugmentConfig.from_dict(stored["config"])
    rec = FrameRecorder(width=width, height=height, renderer=renderer)
    with rec:
        row = simulate_roll(cfg, index, stored["samples"], on_tick=rec.on_tick,
                            on_finish=rec.on_finish)
    def as_stored(f, v):  # packed fields compare as the integers the file holds
        return pack(f, v) if f.packed else np.asarray(v)

    differs = [f.name for f in ROLL_FIELDS
               if not np.array_equal(as_stored(f, row[f.name]), as_stored(f, stored[f.name]),
                                     equal_nan=np.asarray(row[f.name]).dtype.kind == "f"
                                     and not f.packed)]
    s = sample_roll(cfg, index)
    c = s.roll_config(cfg)
    status = {STATUS_OK: "ok", STATUS_FAILED: "failed (object lost)",
              STATUS_TRUNCATED: "truncated"}.get(int(row["status"]), "?")
    what = (f"{Path(path).name} roll {index}: {c.object_name}, x0 {c.x0_m * 1e3:+.1f} mm, angle "
            f"{math.degrees(c.angle0_rad):.0f}°, {c.palm} palm, seed {cfg.seed}"
            + ("" if status == "ok" else f", {status}"))
    n = max(int(row["length"]), 1)
    if rec.frames:
        write_strip(rec.frames, np.nan_to_num(stored["calibrated"][:n]), strip, what=what,
                    force=force, metadata={"etroll:dataset": str(path),
                                           "etroll:index": str(index),
                                           "etroll:matches_stored": str(not differs)})
    return {"index": index, "matches_stored": not differs, "differs": differs,
            "renderer": rec.renderer, "status": status, "frames": len(rec.frames)}


def write_snapshots(out: str | os.PathLike[str], count: int, renderer: str = "auto") -> dict:
    """The snapshot strips of the first ``count`` rolls of the dataset at ``out``, in
    :func:`snapshot_dir` (replaced: they follow from the dataset), each roll run again with
    the frame hook through :func:`simulate_roll` and checked against its stored row
    (:func:`snapshot_stored_roll`). The dataset itself is not touched."""
    d = snapshot_dir(out)
    d.mkdir(exist_ok=True)
    results = [snapshot_stored_roll(out, i, d / snapshot_name(i), renderer=renderer)
               for i in range(count)]
    return {"dir": str(d), "files": [str(d / snapshot_name(r["index"])) for r in results],
            "differ": [r["index"] for r in results if not r["matches_stored"]],
            "renderer": results[0]["renderer"] if results else None}


# A pool worker's state: the queue it reports finished rolls to, and whether it was told to stop.
_WORKER: dict = {"queue": None, "stop": False}


def _worker_init(progress_queue, driver_pid: int) -> None:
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


# ------------------------------------------------------------------ locking
def exclusive(out: Path) -> contextlib.AbstractContextManager[None]:
    """Refuse a second generator on the same output (:func:`common.jobs.exclusive_lock` on
    ``<out>.lock``, removed when the run ends)."""
    return common.jobs.exclusive_lock(
        out.with_name(out.name + ".lock"),
        lambda pid: GeneratorError(f"another generator (pid {pid}) is writing {out}; wait for "
                                   "it or choose another --out"), remove=True)


# ------------------------------------------------------------------ backends
@dataclass
class Plan:
    cfg: AugmentConfig
    out: Path
    samples: int
    size: int  # rolls per shard
    todo: Iterable[int]  # shard indices, lazily
    parts: dict[int, tuple[int, Path]] = field(default_factory=dict)  # k: (stop, path)

    def span(self, k: int) -> tuple[int, int]:
        return shard_span(k, self.cfg.n_rolls, self.size)

    def path(self, k: int) -> Path:
        return shard_dir(self.out) / shard_name(self.cfg.digest(), *self.span(k))


def _ignore_signals() -> None:
    """While stopping: a second Ctrl-C or SIGTERM must not interrupt the clean-up."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _drain(q, on_roll: Callable[[int], None]) -> None:
    while True:
        try:
            start = q.get_nowait()
        except (queue.Empty, OSError, ValueError):
            return
        on_roll(start)


def _run_local(plan: Plan, workers: int, on_done: Callable[[int], None],
               on_roll: Callable[[int], None]) -> None:
    cfg_dict = plan.cfg.to_dict()
    digest = plan.cfg.digest()

    def args(k: int) -> tuple:
        part = plan.parts.get(k)
        return (cfg_dict, str(plan.path(k)), digest, *plan.span(k), plan.samples,
                (part[0], str(part[1])) if part else None)

    if workers == 1:
        for k in plan.todo:
            simulate_shard_to_file(*args(k), report=on_roll)
            on_done(k)
        return
    import multiprocessing as mp

    # forkserver: workers fork from a clean server that has imported the simulation once, so
    # they start fast and inherit no PyBullet client, open HDF5 file or thread of the driver
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["augment.generate", "twin.roll", "twin.taxels"])
    else:
        ctx = mp.get_context("spawn")
    with _Deferred() as signals:  # no signal lands inside the pool's own bookkeeping
        _run_pool(plan, workers, ctx, args, on_done, on_roll, signals)


def _run_pool(plan: Plan, workers: int, ctx, args, on_done, on_roll, signals: _Deferred) -> None:
    progress_q = ctx.Queue()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                               initargs=(progress_q, os.getpid()))

    def wait_some(pending: list) -> set:
        done = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)[0]
        _drain(progress_q, on_roll)
        signals.check()
        return done

    def result(fut):
        try:
            return fut.result()
        except BrokenProcessPool:
            raise GeneratorError("a worker process died; the finished shards are kept: rerun "
                                 "the same command to resume") from None

    try:
        _bounded(plan.todo, 2 * workers, lambda k: pool.submit(simulate_shard_to_file, *args(k)),
                 result, wait_some, lambda k, _count: on_done(k))
    except BaseException:
        _stop_pool(pool)
        raise
    finally:
        pool.shutdown(wait=True)
        _drain(progress_q, on_roll)
        progress_q.close()
        progress_q.join_thread()


class _Deferred:
    """While the pool runs, SIGINT and SIGTERM are only noted, and raised (KeyboardInterrupt,
    _SigTerm) where the driver checks: never half-way through starting a worker process, which
    would leave an unknown worker behind."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._saved: dict = {}

    def __enter__(self) -> _Deferred:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._saved[s] = signal.signal(s, self._note)
        return self

    def _note(self, signum, frame) -> None:
        self.signum = self.signum or signum

    def check(self) -> None:
        if self.signum == signal.SIGTERM:
            raise _SigTerm()
        if self.signum is not None:
            raise KeyboardInterrupt()

    def __exit__(self, *exc) -> None:
        for s, h in self._saved.items():
            signal.signal(s, h)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool cleanly: every worker finishes its current roll, drops its shard (no
    temporary file left) and refuses the queued ones; then the pool shuts down (its queues and
    semaphores released)."""
    for proc in list((pool._processes or {}).values()):
        with contextlib.suppress(ProcessLookupError, OSError):
            os.kill(proc.pid, signal.SIGTERM)
    pool.shutdown(wait=True, cancel_futures=True)


def _bounded(todo: Iterable[int], in_flight: int, submit, result, wait_some,
             on_done: Callable[[int, object], None]) -> None:
    """Keep at most ``in_flight`` shards submitted; hand each finished one to ``on_done`` and
    drop every reference to it, so the driver's memory does not grow with the dataset. ``todo``
    is consumed lazily."""
    it = iter(todo)
    pending: dict = {}
    exhausted = False
    while True:
        while not exhausted and len(pending) < in_flight:
            k = next(it, None)
            if k is None:
                exhausted = True
            else:
                pending[submit(k)] = k
        if not pending:
            return
        for handle in wait_some(list(pending)):
            k = pending.pop(handle)
            on_done(k, result(handle))


def _ray_host_port(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise GeneratorError(f"--ray-address {address!r}: expected HOST:PORT of a Ray cluster's "
                             "head node (e.g. 127.0.0.1:6379)")
    return host, int(port)


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@contextmanager
def _ray_session(address: str | None, workers: int) -> Iterator[object]:
    """Ray, connected to the cluster at ``address`` (or to a new local instance of ``workers``
    CPUs), before any output file exists; shut down on exit if started here. Raises
    :class:`GeneratorError` (one line) for a malformed, unreachable or refusing address."""
    if address is not None:
        host, port = _ray_host_port(address)
        try:  # fail in seconds, not after Ray's minutes of retries
            socket.create_connection((host, port), timeout=RAY_CONNECT_TIMEOUT_S).close()
        except OSError as e:
            reason = "timed out" if isinstance(e, TimeoutError) else (e.strerror or str(e))
            raise GeneratorError(f"cannot reach the Ray cluster at {address}: {reason}"
                                 ) from None
    loopback = address is None or _is_loopback(host)
    saved_env = os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")
    if loopback:
        # Ray replaces a loopback address by the host's network address, and binds a local
        # instance's servers to it; with this setting it stays on 127.0.0.1.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    try:
        import ray
    except ImportError:
        raise GeneratorError("the ray backend needs the cluster extra: "
                             "pip install 'etroll-twin[cluster]'") from None
    import logging

    from ray._private import ray_constants

    saved_flag = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    if loopback and saved_flag is not None:
        ray_constants.ENABLE_RAY_CLUSTER = False  # ray imported before: read at import
    started = False
    # one connection attempt (~40 s against a port that is not a Ray head), not Ray's ~20;
    # the caller's own setting wins
    saved_wait = os.environ.get("RAY_gcs_server_port_wait_time_s")
    if address is not None and saved_wait is None:
        os.environ["RAY_gcs_server_port_wait_time_s"] = "1"
    try:
        if not ray.is_initialized():
            kw: dict = {"address": address} if address else {"num_cpus": workers}
            try:
                ray.init(include_dashboard=False, log_to_driver=False,
                         logging_level=logging.WARNING, **kw)
            except SystemExit as e:  # Ray's own SIGTERM handler, during the connection
                raise GeneratorError(f"stopped (exit {e.code}) while connecting to Ray; nothing "
                                     "written") from None
            except Exception as e:
                line = (str(e).strip().splitlines() or [type(e).__name__])[0]
                raise GeneratorError(f"cannot connect to the Ray cluster at "
                                     f"{address or 'a new local instance'}: {line}") from None
            started = True
        yield ray
    finally:
        if started:
            ray.shutdown()
        if address is not None and saved_wait is None:
            os.environ.pop("RAY_gcs_server_port_wait_time_s", None)
        if loopback:
            if saved_flag is not None:
                ray_constants.ENABLE_RAY_CLUSTER = saved_flag
            if saved_env is None:
                os.environ.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
            else:
                os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = saved_env


def _run_ray(ray, plan: Plan, workers: int, on_done: Callable[[int], None]) -> None:
    """Shards as Ray tasks; each returns its arrays and the driver writes the shard (the
    cluster needs no shared disk). A task whose worker process or node dies is run again, up to
    ``retries`` times (a roll follows from (seed, index), so a rerun gives the same arrays; the
    driver writes a shard once, when its task's result arrives); an error raised by the
    simulation itself is not retried."""
    retries = 3
    task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(compute_shard)
    cfg_dict = ray.put(plan.cfg.to_dict())
    in_flight = 2 * max(1, int(ray.cluster_resources().get("CPU", workers or 1)))
    digest = plan.cfg.digest()
    from common.code import code_digest

    code = code_digest(SIM_PACKAGES)
    lost = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
            ray.exceptions.LocalRayletDiedError, ray.exceptions.ObjectLostError,
            ray.exceptions.OutOfMemoryError)

    # Ray turns an exception raised by a signal handler inside its calls into a plain
    # KeyboardInterrupt: a SIGTERM must still stop the run as SIGTERM (exit 143, not 130)
    sigterm: list[int] = []
    main = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGTERM) if main else None

    def note_sigterm(signum, frame) -> None:
        sigterm.append(signum)
        if callable(before):
            before(signum, frame)

    def call(fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except KeyboardInterrupt:
            if sigterm:
                raise _SigTerm() from None
            raise

    def result(ref) -> dict:
        try:
            return call(ray.get, ref)
        except CodeMismatchError as e:  # Ray's task error subclasses the task's own
            raise GeneratorError(str(getattr(e, "cause", e))) from None
        except lost as e:
            line = (str(e).strip().splitlines() or [""])[0]
            raise GeneratorError(f"a Ray task was lost and not recovered ({type(e).__name__}:"
                                 f" {line}); the finished shards are kept: rerun the same "
                                 "command to resume") from None

    def write(k: int, arrays: dict) -> None:
        write_shard(plan.path(k), arrays, digest, *plan.span(k), part=plan.parts.get(k))
        on_done(k)

    def submit(k: int):
        start, stop = plan.span(k)
        part = plan.parts.get(k)
        return task.remote(cfg_dict, part[0] if part else start, stop, plan.samples, code)

    if callable(before):
        signal.signal(signal.SIGTERM, note_sigterm)
    try:
        _bounded(plan.todo, in_flight,
                 submit, result,
                 lambda pending: call(ray.wait, pending, num_returns=1)[0], write)
    finally:
        if callable(before):
            signal.signal(signal.SIGTERM, before)


# ------------------------------------------------------------------ the generator
@dataclass
class _Master:
    """The master file, rewritten over the finished shards at most every MASTER_INTERVAL_S and
    never more than ~5 % of the run (a rewrite costs ~1.3 ms per finished shard)."""

    out: Path
    cfg: AugmentConfig
    size: int
    samples: int
    finished: set[int] = field(default_factory=set)
    parts: dict[int, tuple[int, Path]] = field(default_factory=dict)  # k: (stop, path)
    next_at: float = 0.0

    def kept(self) -> int:
        n = self.cfg.n_rolls
        return (sum(e - s for s, e in (shard_span(k, n, self.size) for k in self.finished))
                + sum(e - k * self.size for k, (e, _p) in self.parts.items()))

    def rescan(self) -> None:
        """Whole shards and parts as the shard directory holds them, verified."""
        whole, self.parts = kept_spans(shard_dir(self.out), self.cfg.digest(), self.cfg.n_rolls,
                                       self.size)
        self.finished = set(whole)

    def write(self, complete: bool = False) -> None:
        t0 = time.monotonic()
        write_master(self.out, self.cfg, self.size, self.samples, complete,
                     sorted(self.finished), {k: e for k, (e, _p) in self.parts.items()})
        cost = time.monotonic() - t0
        self.next_at = time.monotonic() + max(MASTER_INTERVAL_S, 20 * cost)

    def maybe_write(self) -> None:
        if time.monotonic() >= self.next_at:
            self.write()


def generate(cfg: AugmentConfig, out: str | Path, workers: int | None = None,
             backend: str = "local", ray_address: str | None = None, progress: bool = True,
             shard_size: int | None = None) -> dict:
    """Generate (or resume) the dataset of ``cfg`` at ``out``. Returns a summary dict. Raises
    :class:`GeneratorError` for a refusal (nothing written) and :class:`Interrupted` after
    SIGINT or SIGTERM (the finished shards kept)."""
    from common.files import OutputError, check_output

    out = Path(out)
    if backend not in ("local", "ray"):
        raise GeneratorError(f"unknown backend {backend!r}")
    if ray_address is not None and backend != "ray":
        raise GeneratorError("a Ray address needs the ray backend")
    try:
        check_output(out)
    except OutputError as e:
        raise GeneratorError(f"--out {e}" if str(e).startswith(str(out)) else str(e)) from None
    workers = workers or os.cpu_count() or 1
    samples = max_samples()
    digest = cfg.digest()
    n = cfg.n_rolls
    main = threading.current_thread() is threading.main_thread()
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        with contextlib.ExitStack() as stack:
            ray = (stack.enter_context(_ray_session(ray_address, workers)) if backend == "ray"
                   else None)
            if main:  # after ray.init, which installs its own SIGTERM handler
                signal.signal(signal.SIGTERM, _raise_sigterm)
            stack.enter_context(exclusive(out))
            return _generate_locked(cfg, out, workers, backend, ray, progress, shard_size,
                                    samples, digest, n)
    finally:
        for s, h in saved.items():
            signal.signal(s, h)


def _generate_locked(cfg, out, workers, backend, ray, progress, shard_size, samples, digest,
                     n) -> dict:
    existing = _existing_digest(out)
    if existing is not None and existing[0] != digest:
        raise GeneratorError(f"{out} holds another dataset (config {existing[0]}); "
                             "delete it or choose another --out")
    size = existing[1] if existing is not None else (shard_size or _auto_shard(n))
    sdir = shard_dir(out)
    sdir.mkdir(exist_ok=True)
    for stale in sdir.glob(".*.tmp"):
        stale.unlink(missing_ok=True)
    master = _Master(out, cfg, size, samples)
    master.rescan()
    for k, (_e, stale) in part_files(sdir, digest, n, size).items():
        if k in master.finished:  # its shard was finished after it: the part is superseded
            stale.unlink(missing_ok=True)
    master.write()
    finished = master.finished
    todo = (k for k in range(n_shards(n, size)) if k not in finished)
    plan = Plan(cfg, out, samples, size, todo, dict(master.parts))
    done_before = master.kept()
    bar = _progress(n, done_before, progress)
    reported: dict[int, int] = {}
    t0 = time.perf_counter()

    def on_roll(start: int) -> None:
        k = start // size
        if k not in finished:
            reported[k] = reported.get(k, 0) + 1
            bar.update(1)

    def on_done(k: int) -> None:
        s, e = shard_span(k, n, size)
        part = plan.parts.pop(k, None)
        bar.update(e - s - reported.pop(k, 0) - (part[0] - s if part else 0))
        finished.add(k)
        master.parts.pop(k, None)
        if part is not None:  # the whole shard holds its rows now
            part[1].unlink(missing_ok=True)
        master.maybe_write()

    try:
        if backend == "ray":
            _run_ray(ray, plan, workers, on_done)
        else:
            _run_local(plan, workers, on_done, on_roll)
    except BaseException as e:
        _ignore_signals()
        bar.close()
        # shards finished while the pool stopped, and the parts the stopped workers kept, are
        # on disk but were never reported
        master.rescan()
        master.write(complete=False)
        if isinstance(e, KeyboardInterrupt):
            signum = Interrupted.signal_of(e)
            raise Interrupted(signum, master.kept(), n, out) from None
        raise
    bar.close()
    elapsed = time.perf_counter() - t0
    master.write(complete=True)
    made = n - done_before
    return {"out": str(out), "rolls": n, "generated": made, "resumed": done_before,
            "shards": n_shards(n, size), "workers": workers, "backend": backend,
            "seconds": round(elapsed, 2),
            "rolls_per_hour": round(made / elapsed * 3600, 1) if made and elapsed > 0 else None}


def _auto_shard(n_rolls: int) -> int:
    """Shard size from the roll count alone (never from the worker count, so a resumed run with
    other workers finds the same shards): about 64 shards, 2-256 rolls each, so that the last
    task leaves few workers idle."""
    return int(min(256, max(2, math.ceil(n_rolls / 64))))


def _existing_digest(out: Path) -> tuple[str, int] | None:
    if not out.exists():
        return None
    try:
        with h5py.File(out, "r") as f:
            if f.attrs.get("format") != DATASET_FORMAT:
                raise GeneratorError(f"{out} exists and is not an E-TRoll dataset; "
                                     "choose another --out")
            if int(f.attrs.get("version", -1)) != DATASET_VERSION:
                raise GeneratorError(f"{out} was written by another dataset version")
            return str(f.attrs["digest"]), int(f.attrs["shard_size"])
    except OSError:
        raise GeneratorError(f"{out} exists and is not an HDF5 file; choose another --out"
                             ) from None


class _NoBar:
    def update(self, n: int) -> None: ...
    def close(self) -> None: ...


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="roll", desc="augment", smoothing=0.1,
                dynamic_ncols=True)
