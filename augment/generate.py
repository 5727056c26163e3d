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
worker are in flight (:mod:`common.pool`), so start-up time and memory do not grow with the
number of rolls. The rolls themselves and the shard files are :mod:`augment.simulate`'s; Ray is
:mod:`augment.ray_backend`.

SIGTERM is handled like Ctrl-C: the workers finish their current roll and stop, each keeping
its shard's finished rolls as a part (no temporary file, semaphore or process is left behind),
the master is rewritten over the whole shards and the parts and :class:`Interrupted` is
raised; rerun the same command to resume from them. The Ray backend is
checked and connected before any output file is created; a cluster address on this machine and
a local Ray instance are kept on the loopback interface.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import h5py

import common.jobs
from augment.config import AugmentConfig
from augment.errors import GeneratorError, Interrupted
from augment.layout import (
    DATASET_FORMAT,
    DATASET_VERSION,
    kept_spans,
    max_samples,
    n_shards,
    part_files,
    shard_dir,
    shard_name,
    shard_span,
    write_master,
)
from augment.ray_backend import ray_session, run_ray
from augment.simulate import simulate_shard_to_file, worker_init
from common.pool import process_context, run_pool

#: The shortest time between two rewrites of the master file during a run, in seconds.
MASTER_INTERVAL_S = 5.0

__all__ = ["GeneratorError", "Interrupted", "MASTER_INTERVAL_S", "Plan", "auto_shard_size",
           "exclusive", "generate"]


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


def _drain(q, on_roll: Callable[[int], None]) -> None:
    while True:
        try:
            start = q.get_nowait()
        except (queue.Empty, OSError, ValueError):
            return
        on_roll(start)


def _run_local(plan: Plan, workers: int, on_done: Callable[[int], None],
               on_roll: Callable[[int], None]) -> None:
    """Shards on ``workers`` local processes (:func:`common.pool.run_pool`; stopped, each
    worker finishes its current roll and keeps its shard's finished rolls as a part), or
    inline for one worker."""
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
    ctx = process_context(["augment.simulate", "twin.roll", "twin.taxels"])
    progress_q = ctx.Queue()
    try:
        run_pool(simulate_shard_to_file, plan.todo, args, workers, ctx,
                 lambda k, _count: on_done(k), initializer=worker_init,
                 initargs=(progress_q, os.getpid()),
                 on_poll=lambda: _drain(progress_q, on_roll), stop_running=True,
                 broken=lambda: GeneratorError("a worker process died; the finished rolls are "
                                               "kept: rerun the same command to resume"))
    finally:
        _drain(progress_q, on_roll)
        progress_q.close()
        progress_q.join_thread()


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
            ray = (stack.enter_context(ray_session(ray_address, workers)) if backend == "ray"
                   else None)
            if main:  # after ray.init, which installs its own SIGTERM handler
                signal.signal(signal.SIGTERM, common.jobs.raise_sigterm)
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
    size = existing[1] if existing is not None else (shard_size or auto_shard_size(n))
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
            run_ray(ray, plan, workers, on_done)
        else:
            _run_local(plan, workers, on_done, on_roll)
    except BaseException as e:
        common.jobs.ignore_signals()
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


def auto_shard_size(n_rolls: int) -> int:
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
