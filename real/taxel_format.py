"""The taxel stream's line format: the sample, its parser and writer, the stream's errors.

Line format (also in docs/taxel_stream.md)
------------------------------------------
One ASCII line per sample, terminated by ``\\n`` (``\\r\\n`` accepted), comma-separated, no
spaces::

    <device_time_us>,<p_0>,<p_1>,...,<p_{N-1}>
    123456789,103325.12,103330.40,...

* ``device_time_us``: the device's clock when it sampled, in microseconds, a non-negative
  decimal integer below 2**32. It is monotonic and wraps at 2**32 us (4294.967296 s, ~71.6
  min: a 32-bit microsecond counter such as Arduino's ``micros()``); the reader unwraps it.
* ``p_i``: the raw absolute pressure of taxel i in Pa (what the chip reports, baseline
  included), a non-negative finite decimal number (``103325.12``, ``103325``, ``1.0e5``). N is
  fixed for a stream (12 by default: the E-TRoll finger, ``urdf.spec`` ``TaxelLayout``).
* A line starting with ``#`` is a comment (a device may print a banner); an empty line is
  ignored too. Neither is a sample nor an error.
* Anything else is *malformed*: counted by kind and skipped, never an exception. Kinds:
  ``fields`` (wrong field count), ``time`` (time not a non-negative integer below 2**32),
  ``number`` (a pressure that is not a decimal number), ``nonfinite`` (NaN, inf, overflow),
  ``negative`` (a pressure below 0), ``encoding`` (not ASCII), ``too_long`` (more than
  :data:`MAX_LINE_BYTES` bytes before the newline: discarded up to the next newline), ``parse``
  (a custom parse hook's ``ValueError``), ``shape`` (a hook's sample of the wrong size).

The writer side is :func:`format_sample` (two decimals: the BMP280's quantum is 0.16 Pa, so
rounding to 0.01 Pa moves a reading by at most 0.005 Pa, 3 % of a quantum and 0.1 % of the
~5 Pa noise: lossless enough). Other formats plug in through ``parse``, a callable
``bytes -> TaxelSample | None`` (``None``: not a sample, e.g. a comment; ``ValueError``:
malformed) that returns the device's time as on the wire (the reader unwraps it, see
``TaxelStreamReader``'s ``wrap_s``) and any ``arrival_time_s`` (the reader stamps it).

Parts
-----
* :class:`TaxelSample`: one sample, SI (s, Pa).
* :func:`parse_line` (the default parser) and :func:`format_sample` (the writer), built on
  :func:`split_fields` and :func:`parse_pressures` (shared with :mod:`real.stream_record`).
* The errors: :class:`TaxelStreamError`, :class:`TaxelStreamLost` (the port went away) and
  :class:`MalformedLine` (a line that is not a sample, with its kind).

Elsewhere: the reader of a serial port is :class:`real.tactile.TaxelStreamReader`; the writer
on a pseudo-terminal, for tests and the emulated E-TRoll, is
:class:`real.emulator.EmulatedTaxelPort`; a recording (the same format with the arrival time
first, ``arrival_s,device_us,p_0,...``) is :mod:`real.stream_record`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from urdf.spec import DEFAULT_GRIPPER

# --- constants -----------------------------------------------------------------------------------

#: Taxels per sample by default (urdf.spec TaxelLayout: paper II-A, two strips of six).
DEFAULT_N_TAXELS: int = DEFAULT_GRIPPER.taxels.n_taxels
#: The device clock wraps at 2**32 us (a 32-bit microsecond counter), as a count of us.
DEVICE_TIME_WRAP_US: int = 2**32
#: The same wrap in seconds (4294.967296 s).
DEVICE_TIME_WRAP_S: float = DEVICE_TIME_WRAP_US / 1_000_000
#: Longest line accepted, bytes, newline excluded (assumption: a 12-taxel line is ~140 bytes;
#: 4 KiB leaves room for ~300 taxels and bounds the memory a newline-less flood can take).
MAX_LINE_BYTES: int = 4096
#: Decimals of a pressure written by :func:`format_sample`, Pa (0.01 Pa against the BMP280's
#: 0.16 Pa quantum, twin.sensor BarometerParams.quantum_pa, datasheet).
PRESSURE_DECIMALS: int = 2

_TIME_RE = re.compile(rb"[0-9]{1,10}")
#: A decimal number field (``103325.12``, ``103325``, ``1.0e5``; no NaN, no inf), as bytes.
NUMBER_RE = re.compile(rb"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_NONFINITE = {b"nan", b"+nan", b"-nan", b"inf", b"+inf", b"-inf", b"infinity", b"+infinity",
              b"-infinity"}


# --- errors --------------------------------------------------------------------------------------


class TaxelStreamError(RuntimeError):
    """Base of the taxel stream's errors (port cannot be opened, nothing valid in time, ...)."""


class TaxelStreamLost(TaxelStreamError):
    """The port went away (device unplugged, pty closed). ``port`` names it, ``cause`` says
    what the read reported, ``pending`` holds the samples that had not been drained yet."""

    def __init__(self, port: str, cause: str, pending: list[TaxelSample] | None = None) -> None:
        self.port = port
        self.cause = cause
        self.pending = list(pending or [])
        super().__init__(f"taxel stream on {port} lost: {cause}")


class MalformedLine(ValueError):
    """A line that is not a sample; ``kind`` is one of the kinds in the module docstring."""

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)


# --- the sample ----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TaxelSample:
    """One sample. ``device_time_s``: the device's clock, unwrapped, s. ``arrival_time_s``:
    ``time.monotonic()`` when the line was complete on the host, s (``nan`` from a parser,
    before the reader stamps it). ``pressures_pa``: raw absolute pressures (n,), Pa, a
    read-only float64 copy."""

    device_time_s: float
    arrival_time_s: float
    pressures_pa: np.ndarray

    def __post_init__(self) -> None:
        p = np.array(self.pressures_pa, dtype=np.float64)
        if p.ndim != 1:
            raise ValueError(f"TaxelSample.pressures_pa must be 1-D (n,), got shape {p.shape}")
        p.setflags(write=False)
        object.__setattr__(self, "pressures_pa", p)
        object.__setattr__(self, "device_time_s", float(self.device_time_s))
        object.__setattr__(self, "arrival_time_s", float(self.arrival_time_s))

    @property
    def n_taxels(self) -> int:
        return int(self.pressures_pa.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TaxelSample):
            return NotImplemented
        return (self.device_time_s == other.device_time_s
                and (self.arrival_time_s == other.arrival_time_s
                     or (math.isnan(self.arrival_time_s) and math.isnan(other.arrival_time_s)))
                and np.array_equal(self.pressures_pa, other.pressures_pa))

    __hash__ = None  # type: ignore[assignment]  # holds an array


    def stamped(self, device_time_s: float, arrival_time_s: float) -> TaxelSample:
        """This sample with new times, without copying the (read-only) array again."""
        out = object.__new__(TaxelSample)
        object.__setattr__(out, "device_time_s", float(device_time_s))
        object.__setattr__(out, "arrival_time_s", float(arrival_time_s))
        object.__setattr__(out, "pressures_pa", self.pressures_pa)
        return out


# --- the line format -----------------------------------------------------------------------------


def parse_pressures(fields: list[bytes], first: int = 0) -> np.ndarray:
    """Pressures (n,) Pa from decimal fields; ``first`` is the 0-based field number of
    ``fields[0]`` in the line, for the message. Raises :class:`MalformedLine`."""
    out = np.empty(len(fields))
    for i, f in enumerate(fields):
        if not NUMBER_RE.fullmatch(f):
            kind = "nonfinite" if f.lower() in _NONFINITE else "number"
            raise MalformedLine(kind, f"field {first + i}: {f[:20]!r} is not a finite decimal "
                                      "number")
        v = float(f)
        if not math.isfinite(v):
            raise MalformedLine("nonfinite", f"field {first + i}: {f[:20]!r} overflows")
        if v < 0:
            raise MalformedLine("negative", f"field {first + i}: pressure {v} Pa is negative")
        out[i] = v
    return out


def split_fields(line: bytes, n_fields: int, what: str) -> list[bytes]:
    """``line``'s comma-separated fields, ``n_fields`` of them (``what`` they are, for the
    message). Raises :class:`MalformedLine` (``encoding``, ``fields``)."""
    if not line.isascii():
        raise MalformedLine("encoding", "line is not ASCII")
    fields = line.split(b",")
    if len(fields) != n_fields:
        raise MalformedLine("fields", f"{len(fields)} fields, expected {n_fields} ({what})")
    return fields


def parse_line(line: bytes, n_taxels: int = DEFAULT_N_TAXELS) -> TaxelSample | None:
    """The default parser: one line of the documented format (without its ``\\n``; a trailing
    ``\\r`` is allowed) to a sample whose ``device_time_s`` is the wire's time (wrapped) and
    ``arrival_time_s`` nan. ``None`` for a comment (``#``) or an empty line.
    Raises :class:`MalformedLine` (a ``ValueError``) for anything else."""
    if line.endswith(b"\r"):
        line = line[:-1]
    if not line or line.startswith(b"#"):
        return None
    fields = split_fields(line, n_taxels + 1, f"device time and {n_taxels} pressures")
    t = fields[0]
    if not _TIME_RE.fullmatch(t) or int(t) >= DEVICE_TIME_WRAP_US:
        raise MalformedLine("time", f"device time {t[:20]!r} is not an integer in "
                                    f"[0, 2**32) us")
    return TaxelSample(int(t) / 1_000_000, math.nan, parse_pressures(fields[1:], 1))


def format_sample(device_time_us: int, pressures_pa: Iterable[float] | np.ndarray) -> bytes:
    """One line of the documented format, ``\\n`` included: the writer side (an emulated or real
    E-TRoll). ``device_time_us`` is the device's microsecond clock, a non-negative integer,
    written modulo 2**32 (the 32-bit counter wraps). Pressures in Pa, finite and >= 0, written
    with :data:`PRESSURE_DECIMALS` decimals (0.01 Pa against the chip's 0.16 Pa quantum: the
    rounding moves a reading by at most 0.005 Pa). Raises ValueError."""
    if isinstance(device_time_us, bool) or not isinstance(device_time_us, int | np.integer):
        raise ValueError(f"device_time_us must be an integer, got {device_time_us!r}")
    if device_time_us < 0:
        raise ValueError(f"device_time_us must be >= 0, got {device_time_us}")
    p = np.asarray(pressures_pa, dtype=float)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(f"pressures_pa must be a non-empty 1-D array, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("pressures_pa must be finite")
    if np.any(p < 0):
        raise ValueError(f"pressures_pa must be >= 0 Pa, got min {p.min()}")
    t = int(device_time_us) % DEVICE_TIME_WRAP_US
    body = ",".join(f"{v:.{PRESSURE_DECIMALS}f}" for v in p.tolist())
    return f"{t},{body}\n".encode("ascii")

