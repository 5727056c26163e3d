"""An emulated taxel device on a pseudo-terminal: it writes the stream's line format
(:func:`real.taxel_format.format_sample`) for a :class:`real.tactile.TaxelStreamReader` to read, for
tests and the emulated E-TRoll (:mod:`real.plant`), with the stream's faults on demand (garbage,
truncated lines, the device going away)."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable

import numpy as np

from real.emulator.terminal import Pty
from real.taxel_format import DEFAULT_N_TAXELS, DEVICE_TIME_WRAP_US, format_sample


class EmulatedTaxelPort:
    """A taxel device on a pseudo-terminal: give :attr:`port` (``/dev/pts/N``) to a reader.

    The emulator keeps its own slave descriptor open, so writing to the master never fails with
    EIO while no client has the port open (lines then wait in the pty buffer, ~18 KiB on Linux,
    and are flushed by the client's open). Writes never block: a line that does not fit is
    dropped (``dropped``); a line cut short by a full buffer is counted (``truncated``) and the
    next line starts with a newline so that the client resyncs. Thread-safe. Context manager.
    """

    def __init__(self) -> None:
        self._pty = Pty()
        self.port: str = self._pty.path
        self._lock = threading.Lock()
        self._cut = False
        self.vanished = False
        self.written = 0
        self.dropped = 0
        self.truncated = 0
        self.garbage_bytes = 0

    @property
    def counts(self) -> dict[str, int]:
        with self._lock:
            return {"written": self.written, "dropped": self.dropped,
                    "truncated": self.truncated, "garbage_bytes": self.garbage_bytes}

    def write_sample(self, device_time_us: int, pressures_pa: Iterable[float] | np.ndarray
                     ) -> bool:
        """Write one sample line (:func:`format_sample`; the time wraps at 2**32 us). False if it
        was dropped (buffer full, or the port vanished). Raises ValueError for a bad sample."""
        return self.write_line(format_sample(device_time_us, pressures_pa))

    def write_line(self, line: bytes | str) -> bool:
        """Write one line as given, a ``\\n`` added if it lacks one (fault injection: malformed
        lines). False if dropped."""
        data = line.encode("ascii") if isinstance(line, str) else bytes(line)
        if not data.endswith(b"\n"):
            data += b"\n"
        with self._lock:
            if self._cut:
                data = b"\n" + data
            n = self._write(data)
            if n == len(data):
                self._cut = False
                self.written += 1
                return True
            if n == 0:
                self.dropped += 1
            else:
                self.truncated += 1
                self._cut = True
            return False

    def write_raw(self, data: bytes) -> int:
        """Write bytes as they are (no newline added); the number written (a full buffer cuts)."""
        with self._lock:
            return self._write(bytes(data))

    def write_garbage(self, rng: np.random.Generator, n_bytes: int = 64,
                      n_taxels: int = DEFAULT_N_TAXELS) -> bytes:
        """Fault injection: ``n_bytes`` random bytes from ``rng`` (any value, newlines included),
        then a valid line cut after its first comma and before its end, without a newline.
        The device's next line completes that truncated one into a malformed line (too many
        fields), so a reader loses that one line and resyncs at its newline. Returns the bytes
        as written (a full buffer may cut them)."""
        if n_bytes < 0:
            raise ValueError(f"n_bytes must be >= 0, got {n_bytes}")
        noise = rng.integers(0, 256, int(n_bytes), dtype=np.uint8).tobytes()
        line = format_sample(int(rng.integers(0, DEVICE_TIME_WRAP_US)),
                             rng.uniform(9.0e4, 1.1e5, n_taxels))
        comma = line.index(b",")
        cut = int(rng.integers(comma + 1, len(line) - 1))
        data = noise + line[:cut]
        with self._lock:
            n = self._write(data)
            self.garbage_bytes += n
            return data[:n]

    def vanish(self) -> None:
        """The device goes away: close the master (and the emulator's slave descriptor); a
        client's next read sees the end of the port."""
        with self._lock:
            self.vanished = True
            self._pty.close()

    def close(self) -> None:
        """Close the pty (idempotent)."""
        with self._lock:
            self._pty.close()

    def __enter__(self) -> EmulatedTaxelPort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write(self, data: bytes) -> int:
        """Under the lock: write what fits now, never wait; bytes written."""
        master = self._pty.master
        if master is None:
            return 0
        view = memoryview(data)
        done = 0
        while done < len(data):
            try:
                n = os.write(master, view[done:])
            except BlockingIOError:
                break
            except OSError:  # the pty is gone
                break
            if n <= 0:
                break
            done += n
        return done

