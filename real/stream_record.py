"""A taxel stream recorded to a file and replayed from it.

A recording is the stream's line format (:mod:`real.taxel_format`) with the arrival time first: a
header comment (:data:`RECORDING_MAGIC`), then one line per sample,
``arrival_s,device_us,p_0,...,p_{n-1}``. :class:`StreamRecorder` writes the samples a
:class:`real.tactile.TaxelStreamReader` drains; :func:`replay_stream` yields them again.
"""

from __future__ import annotations

import os
import re
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

from common.files import check_output
from real.taxel_format import (
    NUMBER_RE,
    MalformedLine,
    TaxelSample,
    parse_pressures,
    split_fields,
)

#: Recording header (first line of a file written by StreamRecorder).
RECORDING_MAGIC = "# etroll taxel stream recording v1"


class StreamRecorder:
    """Writes samples to a recording as they are drained: ``rec.write(reader.drain())``.

    A recording is a text file: a header comment, then one line per sample,
    ``arrival_s,device_us,p_0,...,p_{n-1}``: the arrival time (``time.monotonic()``, s, shortest
    round-trip repr), the *unwrapped* device time in integer us (may exceed 2**32), the
    pressures in Pa (shortest round-trip repr: exact). Written incrementally and flushed at each
    ``write`` (not atomically: a crash keeps what was recorded). The path is checked first
    (common.files: a regular file or new, never a device). Context manager."""

    def __init__(self, path: str | os.PathLike[str], n_taxels: int | None = None) -> None:
        self.path = check_output(path)
        self.n_taxels = n_taxels
        self.count = 0
        self._lock = threading.Lock()
        self._f: IO[str] | None = open(self.path, "w", encoding="ascii", newline="\n")
        self._header = False

    def write(self, samples: Iterable[TaxelSample]) -> int:
        """Append ``samples``; the number written. ValueError for a sample of another size than
        the recording's first."""
        lines = []
        with self._lock:
            if self._f is None:
                raise ValueError(f"recording {self.path} is closed")
            for s in samples:
                if self.n_taxels is None:
                    self.n_taxels = s.n_taxels
                if s.n_taxels != self.n_taxels:
                    raise ValueError(f"sample of {s.n_taxels} taxels in a recording of "
                                     f"{self.n_taxels}")
                body = ",".join(repr(v) for v in s.pressures_pa.tolist())
                lines.append(f"{s.arrival_time_s!r},{round(s.device_time_s * 1e6)},{body}\n")
            if not self._header:
                n = "?" if self.n_taxels is None else self.n_taxels
                self._f.write(f"{RECORDING_MAGIC}: arrival_s,device_us,p_0..p_(n-1) Pa; "
                              f"n_taxels={n}\n")
                self._header = True
            self._f.writelines(lines)
            self._f.flush()
            self.count += len(lines)
        return len(lines)

    def close(self) -> None:
        with self._lock:
            if self._f is not None:
                if not self._header:
                    self._f.write(f"{RECORDING_MAGIC}: arrival_s,device_us,p_0..p_(n-1) Pa\n")
                self._f.close()
                self._f = None

    def __enter__(self) -> StreamRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def replay_stream(path: str | os.PathLike[str], realtime: bool = False) -> Iterator[TaxelSample]:
    """The samples of a recording (:class:`StreamRecorder`), in order, with their recorded
    arrival and device times. ``realtime``: sleep so that samples are yielded with the recorded
    arrival spacing. Raises ValueError (``path:line: reason``) for a malformed line."""
    p = Path(path)
    n: int | None = None
    t0_host: float | None = None
    t0_rec = 0.0
    with open(p, "rb") as f:
        for lineno, raw in enumerate(f, 1):
            line = raw.rstrip(b"\n").rstrip(b"\r")
            if not line or line.startswith(b"#"):
                continue
            try:
                if n is None:
                    n = line.count(b",") - 1
                    if n < 1:
                        raise MalformedLine("fields", "expected arrival_s,device_us,p_0,...")
                fields = split_fields(line, n + 2, f"arrival time, device time and {n} pressures")
                if not NUMBER_RE.fullmatch(fields[0]):
                    raise MalformedLine("time", f"arrival time {fields[0][:20]!r} is not a "
                                                "number")
                arrival = float(fields[0])
                if not re.fullmatch(rb"[0-9]+", fields[1]):
                    raise MalformedLine("time", f"device time {fields[1][:20]!r} is not a "
                                                "non-negative integer (us)")
                sample = TaxelSample(int(fields[1]) / 1_000_000, arrival,
                                     parse_pressures(fields[2:], 2))
            except MalformedLine as exc:
                raise ValueError(f"{p}:{lineno}: {exc}") from None
            if realtime:
                now = time.monotonic()
                if t0_host is None:
                    t0_host, t0_rec = now, arrival
                else:
                    wait = t0_host + (arrival - t0_rec) - now
                    if wait > 0:
                        time.sleep(wait)
            yield sample
