"""The pseudo-terminal an emulated device answers on: the host opens :attr:`Pty.path`
(``/dev/pts/N``) as it would a USB serial adapter."""

from __future__ import annotations

import contextlib
import os
import tty


class Pty:
    """A pseudo-terminal pair: the slave in raw mode, the master non-blocking for the emulator.

    The emulator keeps its own slave descriptor open, so that reading or writing the master never
    fails with EIO while no host has the port open (what is written waits in the pty buffer).
    Not thread-safe: its owner closes it under its own lock."""

    def __init__(self) -> None:
        master, slave = os.openpty()
        try:
            tty.setraw(slave)
            os.set_blocking(master, False)
            self.path: str = os.ttyname(slave)
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        self.master: int | None = master
        self._slave: int | None = slave

    def close(self) -> None:
        """Close the master and the emulator's slave descriptor (idempotent): a host's next read
        sees the end of the port."""
        fds = (self.master, self._slave)
        self.master = self._slave = None
        for fd in fds:
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
