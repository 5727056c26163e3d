"""The augmentation generator: rolls from (seed, index), written as shards, joined as one file.

Local workers (a process pool) simulate a shard of consecutive roll indices and write it roll by
roll; Ray tasks return their shard's arrays and the driver writes them (a cluster's workers need
not share the driver's disk). Either way a shard is written under a temporary name in
``<out>.shards/``, fsynced and renamed into place, so a crash (SIGKILL included) never leaves a
half-written shard. ``<out>`` itself is a small HDF5 file of virtual datasets over all shards,
written before the first shard and again at the end; rerunning the same command skips the
finished shards. At most two shards per worker are in flight, so memory stays flat in the
number of rolls.
"""

from __future__ import annotations

import fcntl
import math
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from augment.config import SAMPLED, AugmentConfig, sample_roll
from augment.dataset import (
    DATASET_FORMAT,
    DATASET_VERSION,
    ROLL_FIELDS,
    SHARD_FORMAT,
    field_shape,
    max_samples,
    shard_bounds,
    shard_dir,
    shard_name,
    write_master,
)

STATUS_OK, STATUS_FAILED, STATUS_TRUNCATED = 0, 1, 2


class GeneratorError(RuntimeError):
    """A refusal the user must act on (another generator, another dataset at that path)."""


# ------------------------------------------------------------------ one roll, one shard
def simulate_roll(cfg: AugmentConfig, index: int, samples: int) -> dict[str, np.ndarray]:
    """Roll ``index`` of the dataset: every array padded to ``samples`` rows. The roll runs and
    is sensed by the same functions as ``etroll roll`` (twin.roll.run_roll, twin.taxels.
    sense_roll), from the same random streams (twin.seeds.roll_streams)."""
    from twin.procedure import ProcedureError
    from twin.roll import run_roll
    from twin.taxels import sense_roll, unit

    s = sample_roll(cfg, index)
    v = s.values
    base, calibration = unit()
    array = base.varied(np.random.default_rng(s.sensor_seed), cfg.taxel_gain_spread,
                        cfg.taxel_offset_sd_pa, cfg.hole_offset_tolerance_m,
                        noise_pa=v["noise_pa"])
    out = empty_roll(samples, array.holes_m.size)
    out["label"] = np.int16(s.label)
    for name, _ in SAMPLED:
        out[name] = np.float64(v[name])
    out["taxel_gain"] = array.gains
    out["taxel_baseline_pa"] = array.baselines_pa
    out["taxel_hole_m"] = array.holes_m
    try:
        roll = run_roll(s.roll_config(cfg))
    except ProcedureError:
        out["status"] = np.int8(STATUS_FAILED)
        return out
    tr = sense_roll(roll, array, calibration)
    n = min(roll.samples, samples)
    out["status"] = np.int8(STATUS_OK if roll.samples <= samples else STATUS_TRUNCATED)
    out["length"] = np.int32(n)
    out["raw"][:n] = tr.raw_pa[:n]
    out["calibrated"][:n] = tr.calibrated_n[:n]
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
    return {f.name: np.full(field_shape(f, 1, samples, n_taxels)[1:], f.fill, dtype=f.dtype)
            for f in ROLL_FIELDS}


def compute_shard(cfg_dict: dict, start: int, stop: int, samples: int) -> dict[str, np.ndarray]:
    """Rolls ``start``..``stop``-1 stacked, returned to the driver (the Ray backend, whose
    workers may not share the driver's disk). Arguments are plain data."""
    cfg = AugmentConfig.from_dict(cfg_dict)
    rolls = [simulate_roll(cfg, i, samples) for i in range(start, stop)]
    return {k: np.stack([r[k] for r in rolls]) for k in rolls[0]}


def _shard_writer(path: Path, digest: str, start: int, stop: int, samples: int,
                  rows: Callable[[], Iterator[dict[str, np.ndarray]]]) -> None:
    """Write a shard roll by roll (memory: one roll, whatever the shard size) under a
    temporary name, fsync, rename into place."""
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
            dsets[fld.name].attrs["unit"] = fld.unit
        for j, row in enumerate(rows()):
            for name, ds in dsets.items():
                ds[j] = row[name]
        f.attrs["complete"] = True

    write_hdf5_atomically(path, fill)


def write_shard(path: Path, arrays: dict[str, np.ndarray], digest: str, start: int,
                stop: int) -> None:
    """Write a shard computed elsewhere (stacked arrays)."""
    samples = arrays["raw"].shape[1]
    _shard_writer(path, digest, start, stop, samples,
                  lambda: ({k: v[j] for k, v in arrays.items()} for j in range(stop - start)))


def simulate_shard_to_file(cfg_dict: dict, path: str, digest: str, start: int, stop: int,
                           samples: int) -> int:
    """Simulate rolls ``start``..``stop``-1 and write their shard directly (local workers:
    nothing but the shard index travels back to the driver). Returns the roll count."""
    cfg = AugmentConfig.from_dict(cfg_dict)
    _shard_writer(Path(path), digest, start, stop, samples,
                  lambda: (simulate_roll(cfg, i, samples) for i in range(start, stop)))
    return stop - start


def shard_is_complete(path: Path, digest: str, start: int, stop: int) -> bool:
    try:
        with h5py.File(path, "r") as f:
            return (f.attrs.get("format") == SHARD_FORMAT and f.attrs.get("digest") == digest
                    and bool(f.attrs.get("complete")) and int(f.attrs["start"]) == start
                    and int(f.attrs["stop"]) == stop)
    except (OSError, KeyError):
        return False


# ------------------------------------------------------------------ locking
@contextmanager
def exclusive(out: Path) -> Iterator[None]:
    """Refuse a second generator on the same output. flock is released by the kernel when the
    holder dies, SIGKILL included, so a killed run never blocks its own resume."""
    lock_path = out.with_name(out.name + ".lock")
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.read(fd, 64).decode(errors="replace").strip() or "?"
            raise GeneratorError(f"another generator (pid {other}) is writing {out}; "
                                 "wait for it or choose another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        try:
            yield
        finally:
            lock_path.unlink(missing_ok=True)  # still held: no one else can be inside
    finally:
        os.close(fd)


# ------------------------------------------------------------------ backends
@dataclass
class Plan:
    cfg: AugmentConfig
    out: Path
    samples: int
    bounds: list[tuple[int, int]]
    todo: list[int]


def _run_local(plan: Plan, workers: int, on_done: Callable[[int], None]) -> None:
    cfg_dict = plan.cfg.to_dict()
    sdir, digest = shard_dir(plan.out), plan.cfg.digest()

    def args(k: int) -> tuple:
        return (cfg_dict, str(sdir / shard_name(k)), digest, *plan.bounds[k], plan.samples)

    if workers == 1:
        for k in plan.todo:
            simulate_shard_to_file(*args(k))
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
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        _bounded(plan.todo, 2 * workers, lambda k: pool.submit(simulate_shard_to_file, *args(k)),
                 lambda fut: fut.result(),
                 lambda pending: wait(pending, return_when=FIRST_COMPLETED)[0],
                 lambda k, _count: on_done(k))


def _bounded(todo: list[int], in_flight: int, submit, result, wait_some,
             on_done: Callable[[int, object], None]) -> None:
    """Keep at most ``in_flight`` shards submitted; hand each finished one to ``on_done`` and
    drop every reference to it, so the driver's memory does not grow with the dataset."""
    queue = list(reversed(todo))
    pending: dict = {}
    while queue or pending:
        while queue and len(pending) < in_flight:
            k = queue.pop()
            pending[submit(k)] = k
        for handle in wait_some(list(pending)):
            k = pending.pop(handle)
            on_done(k, result(handle))


def _run_ray(plan: Plan, address: str | None, workers: int | None,
             on_done: Callable[[int], None]) -> None:
    try:
        import ray
    except ImportError:
        raise GeneratorError("the ray backend needs the cluster extra: "
                             "pip install 'etroll-twin[cluster]'") from None
    started = False
    if not ray.is_initialized():
        kw: dict = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, **kw)
        started = True
    try:
        task = ray.remote(num_cpus=1)(compute_shard)
        cfg_dict = ray.put(plan.cfg.to_dict())
        in_flight = 2 * max(1, int(ray.cluster_resources().get("CPU", workers or 1)))
        sdir, digest = shard_dir(plan.out), plan.cfg.digest()

        def write(k: int, arrays: dict) -> None:
            write_shard(sdir / shard_name(k), arrays, digest, *plan.bounds[k])
            on_done(k)

        _bounded(plan.todo, in_flight,
                 lambda k: task.remote(cfg_dict, *plan.bounds[k], plan.samples), ray.get,
                 lambda pending: ray.wait(pending, num_returns=1)[0], write)
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------ the generator
def generate(cfg: AugmentConfig, out: str | Path, workers: int | None = None,
             backend: str = "local", ray_address: str | None = None, progress: bool = True,
             shard_size: int | None = None) -> dict:
    """Generate (or resume) the dataset of ``cfg`` at ``out``. Returns a summary dict."""
    out = Path(out)
    if out.is_dir():
        raise GeneratorError(f"--out {out} is a directory")
    if not out.parent.is_dir():
        raise GeneratorError(f"directory {out.parent} does not exist")
    if not os.access(out.parent, os.W_OK):
        raise GeneratorError(f"directory {out.parent} is not writable")
    if backend not in ("local", "ray"):
        raise GeneratorError(f"unknown backend {backend!r}")
    workers = workers or os.cpu_count() or 1
    samples = max_samples()
    digest = cfg.digest()
    with exclusive(out):
        existing = _existing_digest(out)
        if existing is not None and existing[0] != digest:
            raise GeneratorError(f"{out} holds another dataset (config {existing[0]}); "
                                 "delete it or choose another --out")
        size = existing[1] if existing is not None else (shard_size or _auto_shard(cfg.n_rolls))
        bounds = shard_bounds(cfg.n_rolls, size)
        sdir = shard_dir(out)
        sdir.mkdir(exist_ok=True)
        for stale in sdir.glob(".*.tmp"):
            stale.unlink(missing_ok=True)
        write_master(out, cfg, size, samples, complete=False)
        todo = [k for k, (s, e) in enumerate(bounds)
                if not shard_is_complete(sdir / shard_name(k), digest, s, e)]
        plan = Plan(cfg, out, samples, bounds, todo)
        done_before = cfg.n_rolls - sum(bounds[k][1] - bounds[k][0] for k in todo)
        bar = _progress(cfg.n_rolls, done_before, progress)
        t0 = time.perf_counter()

        def on_done(k: int) -> None:
            s, e = bounds[k]
            bar.update(e - s)

        try:
            if backend == "ray":
                _run_ray(plan, ray_address, workers, on_done)
            else:
                _run_local(plan, workers, on_done)
        finally:
            bar.close()
        elapsed = time.perf_counter() - t0
        write_master(out, cfg, size, samples, complete=True)
    made = cfg.n_rolls - done_before
    return {"out": str(out), "rolls": cfg.n_rolls, "generated": made, "resumed": done_before,
            "shards": len(bounds), "workers": workers, "backend": backend,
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

