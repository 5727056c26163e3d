"""What a long, resumable, multi-process command shares (``etroll augment``, ``etroll
features``): one writer at a time (flock), pool workers that leave when their driver dies, and
SIGINT / SIGTERM turned into one exception that says what was kept."""

from __future__ import annotations

import fcntl
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


class SigTerm(KeyboardInterrupt):
    """Raised in a driver by its SIGTERM handler (:func:`raise_sigterm`)."""


def raise_sigterm(signum, frame) -> None:
    raise SigTerm()


def ignore_signals() -> None:
    """While stopping: a second Ctrl-C or SIGTERM must not interrupt the clean-up (in the main
    thread; elsewhere signals are not delivered anyway)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


class Interrupted(KeyboardInterrupt):
    """SIGINT (Ctrl-C) or SIGTERM stopped the run; what was finished is kept. Subclasses say
    what in ``__str__``, after :attr:`what_stopped`."""

    def __init__(self, signum: int, *args: object) -> None:
        super().__init__(signum, *args)
        self.signum = signum

    @classmethod
    def signal_of(cls, err: BaseException) -> int:
        """The signal behind a KeyboardInterrupt caught in the driver."""
        return signal.SIGTERM if isinstance(err, SigTerm) else signal.SIGINT

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    @property
    def what_stopped(self) -> str:
        return "terminated (SIGTERM)" if self.signum == signal.SIGTERM else "interrupted"


@contextmanager
def exclusive_lock(lock_path: Path, refuse: Callable[[str], Exception],
                   remove: bool = False) -> Iterator[None]:
    """Hold ``lock_path`` (flock, released by the kernel when the holder dies, SIGKILL
    included, so a killed run never blocks its own resume; the file gets the umask's
    permissions and holds the holder's pid). Another holder: raise ``refuse(its pid)``.
    ``remove``: delete the lock file on the way out (while still held)."""
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.read(fd, 64).decode(errors="replace").strip() or "?"
            raise refuse(other) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        try:
            yield
        finally:
            if remove:
                lock_path.unlink(missing_ok=True)  # still held: no one else can be inside
    finally:
        os.close(fd)


def watch_driver(pid: int) -> None:
    """In a pool worker: a daemon thread that ends the process within a second of its driver's
    death (SIGKILL), instead of waiting for work for ever (a temporary file may stay: the next
    run removes it)."""

    def watch() -> None:
        while True:
            time.sleep(0.5)
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:
                pass

    threading.Thread(target=watch, daemon=True, name="driver-watch").start()
