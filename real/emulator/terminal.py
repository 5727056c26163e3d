"""The pseudo-terminal an emulated device answers on: the host opens :attr:`Pty.path`
(``/dev/pts/N``) as it would a USB serial adapter."""

from __future__ import annotations

import array
import contextlib
import fcntl
import os
import re
import sys
import termios
import tty

#: termios speed constant -> bit/s, for the rates this module's Python defines (B57600, ...).
_SPEEDS = {getattr(termios, name): int(name[1:]) for name in dir(termios)
           if re.fullmatch(r"B\d+", name) and int(name[1:]) > 0}
#: Linux's "other rate" speed flag (asm-generic/termbits.h): the rate is in termios2's
#: c_ospeed, read with the TCGETS2 ioctl (asm-generic/ioctls.h: _IOR('T', 0x2A, termios2), a
#: 44-byte struct whose c_ospeed is its eleventh 32-bit word). Not defined by every arch's
#: headers the same way, so it is used on x86 and ARM Linux only.
_BOTHER = 0o010000
_TCGETS2 = 0x802C542A
_TERMIOS2_OSPEED = 10
_HAS_TCGETS2 = sys.platform.startswith("linux") and os.uname().machine in (
    "x86_64", "i686", "aarch64", "armv7l")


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

    def speed(self) -> int | None:
        """The line speed the host set on the slave (bit/s: pyserial's and the SDK's baudrate),
        or None when it cannot be read. A pty moves bytes at memory speed whatever its speed;
        the emulator reads it to know which servos can hear the host (:mod:`real.emulator.wire`)."""
        slave = self._slave
        if slave is None:
            return None
        try:
            code = termios.tcgetattr(slave)[5]
        except (OSError, termios.error):
            return None
        if code in _SPEEDS:
            return _SPEEDS[code]
        if code == _BOTHER and _HAS_TCGETS2:
            buf = array.array("I", [0] * 11)
            try:
                fcntl.ioctl(slave, _TCGETS2, buf)
            except OSError:
                return None
            return int(buf[_TERMIOS2_OSPEED]) or None
        return None

    def close(self) -> None:
        """Close the master and the emulator's slave descriptor (idempotent): a host's next read
        sees the end of the port."""
        fds = (self.master, self._slave)
        self.master = self._slave = None
        for fd in fds:
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
