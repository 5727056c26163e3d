"""The one bounded process pool of the project's long jobs (augment's shards, the stored
features' files).

At most ``2 * workers`` tasks are in flight, so the driver's memory does not grow with the
job; the to-do list is consumed lazily. While the pool runs, SIGINT and SIGTERM are only noted
and raised where the driver checks (every 0.25 s), never half-way through starting a worker
process, which would leave an unknown worker behind. Stopped, the pool lets the running tasks
end as their workers decide (``stop_running``: each worker is sent SIGTERM, and stops at its
next safe point) and drops the queued ones; no process, queue or semaphore is left behind.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from common.jobs import SigTerm

T = TypeVar("T")

#: How often the driver looks at finished tasks, signals and progress, in seconds.
POLL_S = 0.25


def process_context(preload: list[str]) -> Any:
    """A multiprocessing context: forkserver (workers fork from a clean server that imported
    ``preload`` once, so they start fast and inherit no PyBullet client, open HDF5 file or
    thread of the driver), or spawn where there is no forkserver."""
    import multiprocessing as mp

    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(preload)
        return ctx
    return mp.get_context("spawn")


class SignalGuard:
    """While the pool runs, SIGINT and SIGTERM are only noted, and raised (KeyboardInterrupt,
    :class:`common.jobs.SigTerm`) by :meth:`check`. Outside the main thread it does nothing."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._saved: dict = {}

    def __enter__(self) -> SignalGuard:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._saved[s] = signal.signal(s, self._note)
        return self

    def _note(self, signum, frame) -> None:
        self.signum = self.signum or signum

    def check(self) -> None:
        if self.signum == signal.SIGTERM:
            raise SigTerm()
        if self.signum is not None:
            raise KeyboardInterrupt()

    def __exit__(self, *exc) -> None:
        for s, h in self._saved.items():
            signal.signal(s, h)


def bounded(todo: Iterable[T], in_flight: int, submit: Callable[[T], Any],
            result: Callable[[Any], Any], wait_some: Callable[[list], Iterable],
            on_done: Callable[[T, Any], None]) -> None:
    """Keep at most ``in_flight`` tasks submitted (``submit(task)`` returns a handle); hand
    each finished one's ``result(handle)`` to ``on_done(task, result)`` and drop every
    reference to it. ``todo`` is consumed lazily; ``wait_some(handles)`` returns the finished
    ones (a process pool's futures, or Ray's object refs)."""
    it = iter(todo)
    pending: dict = {}
    exhausted = False
    while True:
        while not exhausted and len(pending) < in_flight:
            task = next(it, None)
            if task is None:
                exhausted = True
            else:
                pending[submit(task)] = task
        if not pending:
            return
        for handle in wait_some(list(pending)):
            task = pending.pop(handle)
            on_done(task, result(handle))


def run_pool(fn: Callable[..., Any], todo: Iterable[T], args: Callable[[T], tuple],
             workers: int, ctx: Any, on_done: Callable[[T, Any], None], *,
             initializer: Callable[..., None] | None = None, initargs: tuple = (),
             on_poll: Callable[[], None] | None = None, stop_running: bool = False,
             broken: Callable[[], Exception]) -> None:
    """Run ``fn(*args(task))`` for every task of ``todo`` on ``workers`` processes of ``ctx``
    (:func:`process_context`), at most two per worker in flight; ``on_done(task, result)`` in
    the driver as each finishes, ``on_poll()`` every :data:`POLL_S`. A worker process that
    dies raises ``broken()``; SIGINT and SIGTERM raise KeyboardInterrupt and SigTerm at the
    next poll (:class:`SignalGuard`), after the pool has stopped (``stop_running``: the
    running tasks' workers are sent SIGTERM first)."""
    with SignalGuard() as signals:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=initializer,
                                   initargs=initargs)

        def wait_some(pending: list) -> set:
            done = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)[0]
            if on_poll is not None:
                on_poll()
            signals.check()
            return done

        def result(fut):
            try:
                return fut.result()
            except BrokenProcessPool:
                raise broken() from None

        try:
            bounded(todo, 2 * workers, lambda task: pool.submit(fn, *args(task)), result,
                    wait_some, on_done)
        except BaseException:
            if stop_running:
                for proc in list((pool._processes or {}).values()):
                    with contextlib.suppress(ProcessLookupError, OSError):
                        os.kill(proc.pid, signal.SIGTERM)
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        finally:
            pool.shutdown(wait=True)
