"""The taxel stream's reader: the sensing finger's barometers over a serial line, read in the
background.

The line format (one sample a line, ``<device_time_us>,<p_0>,...,<p_{N-1}>``), the sample
(:class:`~real.taxel_format.TaxelSample`), its parser and writer and the stream's errors are
:mod:`real.taxel_format` (also docs/taxel_stream.md); another format plugs in through
``parse``, a callable ``bytes -> TaxelSample | None`` (see there).

:class:`TaxelStreamReader` opens the port with pyserial, splits, stamps (``time.monotonic()``
when the line was complete), parses and validates in a thread that waits in ``select`` (no busy
loop); keeps the latest sample, a bounded queue since the last :meth:`drain
<TaxelStreamReader.drain>` (drop-oldest, counted) and counters (:meth:`stats
<TaxelStreamReader.stats>`). A lost port (unplugged: the read fails, or EOF/EIO on a pty) stops
the thread and makes the next ``latest``/``drain``/``wait_for_first`` raise
:class:`~real.taxel_format.TaxelStreamLost` naming the port.

Elsewhere: the writer on a pseudo-terminal, for tests and the emulated E-TRoll, is
:class:`real.emulator.EmulatedTaxelPort`; a recording (the same format with the arrival time
first, ``arrival_s,device_us,p_0,...``) is :mod:`real.stream_record`.
"""

from __future__ import annotations

import collections
import errno
import math
import os
import select
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import serial

from real.taxel_format import (
    DEFAULT_N_TAXELS,
    DEVICE_TIME_WRAP_S,
    MAX_LINE_BYTES,
    MalformedLine,
    TaxelSample,
    TaxelStreamError,
    TaxelStreamLost,
    parse_line,
)
from urdf.spec import DEFAULT_GRIPPER

try:
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, serial.SerialException,
                                                     termios.error, ValueError, TypeError)
except ImportError:  # pragma: no cover - Windows
    _PORT_ERRORS = (OSError, serial.SerialException, ValueError, TypeError)

# --- constants -----------------------------------------------------------------------------------

#: The device's nominal sample rate, Hz (paper III-C, urdf.spec). Only documentation and the
#: emulator's default: the reader estimates the period from the stream itself.
NOMINAL_RATE_HZ: float = DEFAULT_GRIPPER.taxels.sample_rate_hz
#: Default baud rate, bit/s (assumption: the usual Arduino-class USB serial setting; 12 taxels
#: at 45 Hz are ~150 B x 45 = 6.8 kB/s, well inside 115200 baud = 11.5 kB/s).
DEFAULT_BAUD: int = 115200
#: Default capacity of the queue of undrained samples (assumption: one minute at 45 Hz).
DEFAULT_QUEUE_SAMPLES: int = 2700
#: A device-time step larger than this many estimated periods is a gap (the brief's 1.5: one
#: missing sample at a steady rate makes a 2-period step; jitter of half a period is not a gap).
GAP_FACTOR: float = 1.5
#: Device-time steps kept for the period estimate (their median), count (~1.4 s at 45 Hz).
PERIOD_WINDOW: int = 64
#: Steps needed before the period is estimated and gaps are detected, count (assumption).
MIN_STEPS_FOR_PERIOD: int = 8
#: Samples kept for the arrival-jitter figure, count (~5.7 s at 45 Hz).
JITTER_WINDOW: int = 256
#: How long a stopping reader goes on reading what is already on the line, at most, s: the
#: samples sent before stop() are received (a 45 Hz stream puts one on the line every 22 ms).
STOP_DRAIN_S = 0.1
#: A stopping reader stops once the line has been quiet this long, s: the bytes of a line
#: still crossing the wire arrive within it (a 100-byte sample takes 8.7 ms at 115,200 baud,
#: and a USB-serial adapter holds bytes for up to its latency timer, 16 ms on an FTDI by
#: default); reading only what the port held at that instant dropped the tail of a burst
#: that a loaded host was still passing through its pseudo-terminal.
STOP_QUIET_S = 0.02
#: Longest wait of the reader thread in one select call, s (it is woken at once by data or by
#: stop(); this only bounds how long a missed wake-up could go unnoticed).
SELECT_TIMEOUT_S: float = 0.5
#: Bytes asked of pyserial per read (one read takes everything waiting, up to this).
READ_CHUNK_BYTES: int = 65536
#: How long stop() waits for the reader thread, s.
JOIN_TIMEOUT_S: float = 5.0

# --- the reader ----------------------------------------------------------------------------------

Parser = Callable[[bytes], "TaxelSample | None"]


def _open_serial(port: str, baud: int) -> Any:
    """pyserial on ``port``, non-blocking reads. pyserial already ignores the EINVAL/ENOTTY of the
    modem-line ioctls (DTR/RTS) on a pseudo-terminal; if another errno of those ioctls still
    fails the open, it is retried once without touching the modem lines."""
    try:
        return serial.Serial(port, baud, timeout=0)
    except serial.SerialException as exc:
        first = exc
        if not os.path.exists(port) or getattr(exc, "errno", None) == errno.ENOENT:
            raise TaxelStreamError(f"cannot open taxel stream port {port}: {exc}") from exc
    except (OSError, ValueError) as exc:
        raise TaxelStreamError(f"cannot open taxel stream port {port}: {exc}") from exc
    try:  # no DTR/RTS ioctl: dsrdtr/rtscts mark the lines as driven by the hardware
        ser = serial.Serial(None, baud, timeout=0, dsrdtr=True)
        ser.port = port
        ser.open()
        return ser
    except (OSError, serial.SerialException, ValueError):
        raise TaxelStreamError(f"cannot open taxel stream port {port}: {first}") from first


class TaxelStreamReader:
    """Reads a taxel stream in a background thread. Thread-safe.

    ``port``: serial device (``/dev/ttyACM0``, a pty's ``/dev/pts/N``). ``baud``: bit/s.
    ``n_taxels``: pressures per sample, fixed for the stream. ``parse``: the line parser
    (default :func:`parse_line` for ``n_taxels``). ``queue_size``: undrained samples kept
    (drop-oldest beyond, counted as ``dropped``). ``wrap_s``: the device clock's wrap, s
    (2**32 us; ``None``: a clock that does not wrap).

    The device time is unwrapped by the shortest way round: a step back of less than half the
    wrap (~35.8 min) is counted as ``backwards`` (a device reset) and kept; so a silence longer
    than half the wrap is ambiguous. The period is the median of the last :data:`PERIOD_WINDOW`
    device-time steps; a step above :data:`GAP_FACTOR` periods is a gap (``gaps``, and
    ``missed``, the samples it is estimated to have lost), detected once
    :data:`MIN_STEPS_FOR_PERIOD` steps are known.
    """

    def __init__(self, port: str, baud: int = DEFAULT_BAUD, n_taxels: int = DEFAULT_N_TAXELS,
                 parse: Parser | None = None, *, queue_size: int = DEFAULT_QUEUE_SAMPLES,
                 wrap_s: float | None = DEVICE_TIME_WRAP_S) -> None:
        if isinstance(n_taxels, bool) or not isinstance(n_taxels, int) or n_taxels < 1:
            raise ValueError(f"n_taxels must be an integer >= 1, got {n_taxels!r}")
        if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
            raise ValueError(f"queue_size must be an integer >= 1, got {queue_size!r}")
        if not isinstance(baud, int) or baud <= 0:
            raise ValueError(f"baud must be a positive integer, got {baud!r}")
        if wrap_s is not None and not (math.isfinite(wrap_s) and wrap_s > 0):
            raise ValueError(f"wrap_s must be a positive finite number of seconds or None, "
                             f"got {wrap_s!r}")
        if parse is not None and not callable(parse):
            raise ValueError(f"parse must be callable bytes -> TaxelSample | None, got {parse!r}")
        self.port = str(port)
        self.baud = baud
        self.n_taxels = n_taxels
        self.queue_size = queue_size
        self.wrap_s = wrap_s
        self._parse: Parser = parse if parse is not None else (
            lambda line: parse_line(line, n_taxels))
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._serial: Any = None
        self._port_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._started = False
        # state, under the lock
        self._latest: TaxelSample | None = None
        self._queue: collections.deque[TaxelSample] = collections.deque()
        self._counts = dict.fromkeys(("bytes", "lines", "samples", "ignored", "malformed",
                                      "dropped", "gaps", "missed", "backwards"), 0)
        self._malformed_kinds: collections.Counter[str] = collections.Counter()
        self._last_error: str | None = None
        self._lost: str | None = None
        self._failure: BaseException | None = None
        # owned by the thread (read under the lock by stats)
        self._last_raw: float | None = None
        self._last_dev: float | None = None
        self._wraps = 0
        self._steps: collections.deque[float] = collections.deque(maxlen=PERIOD_WINDOW)
        self._jitter: collections.deque[tuple[float, float]] = collections.deque(
            maxlen=JITTER_WINDOW)

    # --- life cycle -------------------------------------------------------------------------------

    def start(self) -> TaxelStreamReader:
        """Open the port (input flushed by pyserial) and start the thread. A reader runs once:
        after ``stop()`` or a loss, make a new one. Raises TaxelStreamError."""
        if self._started:
            raise TaxelStreamError(f"taxel stream reader on {self.port} already started "
                                   "(a reader runs once: make a new one)")
        self._started = True
        self._serial = _open_serial(self.port, self.baud)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._thread = threading.Thread(target=self._run, name=f"TaxelStreamReader({self.port})",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the port (idempotent). What is already on the line is
        read first (until the line has been quiet for ``STOP_QUIET_S``, for up to
        ``STOP_DRAIN_S``), so a sample sent before the call is received;
        samples received stay available to ``latest()`` and ``drain()``."""
        self._stop.set()
        if self._wake_w is not None:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=JOIN_TIMEOUT_S)
            if self._thread.is_alive():  # pragma: no cover - a hung parse hook
                raise TaxelStreamError(f"taxel stream reader on {self.port} did not stop "
                                       f"within {JOIN_TIMEOUT_S} s")
        self._close_port()
        for name in ("_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                setattr(self, name, None)
                try:
                    os.close(fd)
                except OSError:
                    pass
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> TaxelStreamReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def lost(self) -> bool:
        """Whether the port went away (the thread has stopped)."""
        with self._lock:
            return self._lost is not None

    # --- consumer API -----------------------------------------------------------------------------

    def latest(self) -> TaxelSample | None:
        """The newest valid sample, or None before the first. Raises TaxelStreamLost."""
        with self._lock:
            self._raise_if_dead()
            return self._latest

    def drain(self) -> list[TaxelSample]:
        """Every sample since the last drain, oldest first (at most ``queue_size``: the oldest
        are dropped beyond, see ``stats()['dropped']``). Raises TaxelStreamLost, whose
        ``pending`` holds the undrained samples."""
        with self._lock:
            self._raise_if_dead()
            out = list(self._queue)
            self._queue.clear()
            return out

    def wait_for_first(self, timeout_s: float) -> TaxelSample:
        """Wait until a valid sample has arrived (at once if one already has) and return the
        newest. Raises TaxelStreamError if none arrives within ``timeout_s`` s (the message says
        what did arrive), TaxelStreamLost if the port goes away."""
        if not (isinstance(timeout_s, int | float) and timeout_s >= 0):
            raise ValueError(f"timeout_s must be a number >= 0, got {timeout_s!r}")
        if not self._started:
            raise TaxelStreamError(f"taxel stream reader on {self.port} not started")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                self._raise_if_dead()
                if self._latest is not None:
                    return self._latest
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    break
                self._cond.wait(left)
            c = self._counts
            why = f"; last malformed line: {self._last_error}" if self._last_error else ""
            state = "the reader was stopped" if self._stop.is_set() else f"within {timeout_s} s"
            raise TaxelStreamError(
                f"no valid taxel sample on {self.port} {state} ({c['bytes']} bytes, "
                f"{c['lines']} lines: {c['malformed']} malformed, {c['ignored']} comments or "
                f"empty; expected 'device_us,p0..p{self.n_taxels - 1}' at {self.baud} "
                f"baud){why}")

    def stats(self) -> dict[str, Any]:
        """Counters and timing, a snapshot (never raises):

        ``bytes``, ``lines`` (complete or discarded lines: ``samples + ignored + malformed``),
        ``samples``, ``ignored`` (comments, empty lines), ``malformed`` and ``malformed_kinds``
        (by kind), ``dropped`` (queue overflow), ``gaps``, ``missed`` (samples estimated lost in
        the gaps), ``backwards`` (device time stepped back), ``queued``, ``lost`` (bool),
        ``lost_cause``, ``last_error`` (the last malformed line's reason), ``period_s`` and
        ``rate_hz`` (from the device time, None before enough samples), ``arrival_jitter_s``
        (sd of the arrival time about a straight-line fit on the device time over the last
        :data:`JITTER_WINDOW` samples: host latency variation with any clock-rate mismatch
        removed), ``arrival_spread_s`` (max - min of those residuals), ``jitter_samples``."""
        with self._lock:
            out: dict[str, Any] = dict(self._counts)
            out["malformed_kinds"] = dict(self._malformed_kinds)
            out["queued"] = len(self._queue)
            out["lost"] = self._lost is not None
            out["lost_cause"] = self._lost
            out["last_error"] = self._last_error
            out["port"] = self.port
            period = self._period()
            pairs = np.array(self._jitter, dtype=float).reshape(-1, 2)
        out["period_s"] = period
        out["rate_hz"] = 1.0 / period if period else None
        out["jitter_samples"] = int(pairs.shape[0])
        out["arrival_jitter_s"] = None
        out["arrival_spread_s"] = None
        if pairs.shape[0] >= 3 and np.ptp(pairs[:, 0]) > 0:
            dev = pairs[:, 0] - pairs[0, 0]
            arr = pairs[:, 1] - pairs[0, 1]
            coef = np.polyfit(dev, arr, 1)
            resid = arr - np.polyval(coef, dev)
            out["arrival_jitter_s"] = float(np.std(resid))
            out["arrival_spread_s"] = float(np.ptp(resid))
        return out

    # --- internals --------------------------------------------------------------------------------

    def _raise_if_dead(self) -> None:
        """Under the lock."""
        if self._failure is not None:
            raise TaxelStreamError(f"taxel stream reader on {self.port} stopped: the parse hook "
                                   f"raised {type(self._failure).__name__}: {self._failure}"
                                   ) from self._failure
        if self._lost is not None:
            pending = list(self._queue)
            self._queue.clear()
            raise TaxelStreamLost(self.port, self._lost, pending)

    def _period(self) -> float | None:
        """Under the lock."""
        if len(self._steps) < MIN_STEPS_FOR_PERIOD:
            return None
        p = float(np.median(np.fromiter(self._steps, dtype=float)))
        return p if p > 0 else None

    def _close_port(self) -> None:
        with self._port_lock:
            ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except _PORT_ERRORS:
                pass

    def _run(self) -> None:
        ser = self._serial
        buf = bytearray()
        discarding = False
        try:
            fd = ser.fileno()
            drain_until = None
            while True:
                if drain_until is None and self._stop.is_set():
                    # stopping: what is already on the line is read first (a sample sent
                    # before stop() is a sample received), for at most STOP_DRAIN_S
                    drain_until = time.monotonic() + STOP_DRAIN_S
                try:
                    wait = SELECT_TIMEOUT_S if drain_until is None else \
                        max(0.0, min(STOP_QUIET_S, drain_until - time.monotonic()))
                    ready, _, _ = select.select([fd] if drain_until is not None else
                                                [fd, self._wake_r], [], [], wait)
                    if fd not in ready:
                        if drain_until is not None:
                            return
                        continue
                    if drain_until is not None and time.monotonic() > drain_until:
                        return
                    chunk = ser.read(READ_CHUNK_BYTES)
                except _PORT_ERRORS as exc:
                    if not self._stop.is_set():
                        self._set_lost(f"{type(exc).__name__}: {exc}")
                    return
                now = time.monotonic()
                if not chunk:  # pyserial raises on EOF already; kept for other ports
                    self._set_lost("end of file (device disconnected)")
                    return
                with self._lock:
                    self._counts["bytes"] += len(chunk)
                buf += chunk
                start = 0
                while True:
                    i = buf.find(b"\n", start)
                    if i < 0:
                        break
                    line = bytes(buf[start:i])
                    start = i + 1
                    if discarding:  # the end of an over-long line: already counted
                        discarding = False
                        continue
                    self._handle(line, now)
                del buf[:start]
                if len(buf) > MAX_LINE_BYTES and not discarding:
                    self._malformed("too_long", f"line longer than {MAX_LINE_BYTES} bytes "
                                                "without a newline (discarded)")
                    discarding = True
                if discarding:
                    buf.clear()
        except BaseException as exc:  # a parse hook's bug: surfaced by the next call
            with self._cond:
                self._failure = exc
                self._cond.notify_all()
        finally:
            self._close_port()

    def _set_lost(self, cause: str) -> None:
        with self._cond:
            self._lost = cause
            self._cond.notify_all()

    def _malformed(self, kind: str, message: str) -> None:
        with self._lock:
            self._counts["lines"] += 1
            self._counts["malformed"] += 1
            self._malformed_kinds[kind] += 1
            self._last_error = f"{kind}: {message}"

    def _handle(self, line: bytes, now: float) -> None:
        if len(line) > MAX_LINE_BYTES:
            self._malformed("too_long", f"line of {len(line)} bytes, longer than "
                                        f"{MAX_LINE_BYTES}")
            return
        try:
            s = self._parse(line)
        except MalformedLine as exc:
            self._malformed(exc.kind, str(exc))
            return
        except ValueError as exc:  # UnicodeDecodeError included
            self._malformed("parse", f"{type(exc).__name__}: {exc}")
            return
        if s is None:
            with self._lock:
                self._counts["lines"] += 1
                self._counts["ignored"] += 1
            return
        if not isinstance(s, TaxelSample):
            raise TypeError(f"parse hook returned {type(s).__name__}, expected TaxelSample "
                            "or None")
        p = s.pressures_pa
        if p.shape != (self.n_taxels,):
            self._malformed("shape", f"{p.shape[0]} pressures, expected {self.n_taxels}")
            return
        if not np.all(np.isfinite(p)):
            self._malformed("nonfinite", "a pressure is not finite")
            return
        if np.any(p < 0):
            self._malformed("negative", "a pressure is negative")
            return
        raw = s.device_time_s
        if not (math.isfinite(raw) and raw >= 0):
            self._malformed("time", f"device time {raw} s is not finite and >= 0")
            return
        dev, step, backwards = self._unwrap(raw)
        sample = s.stamped(dev, now)
        with self._cond:
            c = self._counts
            c["lines"] += 1
            c["samples"] += 1
            if backwards:
                c["backwards"] += 1
                self._jitter.clear()
            elif step is not None:
                period = self._period()
                if period is not None and step > GAP_FACTOR * period:
                    c["gaps"] += 1
                    c["missed"] += max(1, round(step / period) - 1)
                self._steps.append(step)
            self._jitter.append((dev, now))
            if len(self._queue) >= self.queue_size:
                self._queue.popleft()
                c["dropped"] += 1
            self._queue.append(sample)
            first = self._latest is None
            self._latest = sample
            if first:
                self._cond.notify_all()

    def _unwrap(self, raw: float) -> tuple[float, float | None, bool]:
        """(unwrapped device time s, forward step s or None, stepped back?). The unwrapped time
        is ``raw + k * wrap_s`` with an integer wrap count k (no accumulated rounding)."""
        last_raw, last_dev = self._last_raw, self._last_dev
        self._last_raw = raw
        w = self.wrap_s
        if w is not None and last_raw is not None:
            if raw < last_raw - w / 2:
                self._wraps += 1
            elif raw > last_raw + w / 2:
                self._wraps -= 1
        dev = raw + self._wraps * w if w is not None and self._wraps else raw
        self._last_dev = dev
        if last_dev is None:
            return dev, None, False
        d = dev - last_dev
        if d < 0:
            return dev, None, True
        return dev, d, False
