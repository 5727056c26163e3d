"""Twin sessions read for comparison (``etroll compare``, its ``--floor``, the report's
overlay), and written for it (:func:`write_session`).

A session file (HDF5, read with h5py; :func:`write_session` writes one)::

    /                       attrs: format = "etroll-session", rate_hz (45.0)
    /t                      (T,)    s
    /real/raw               (T, C)  Pa  absolute, as the real sensor streamed it (NaN: no sample)
    /predicted/raw          (T, C)  Pa  what the twin predicted, causally, tick by tick
    /taxels/used_channels   (K,)    0-based channels the paper used
    /taxels/calibration_slope, /taxels/calibration_intercept   (C,)  Pa/N, Pa

:func:`load_session` calibrates both streams with the session's calibration ((raw - intercept)
/ slope, N), re-zeroes each on its own rest samples (the ticks before the strip first feels the
object: a barometer reads absolute pressure, so the session's calibration intercepts, fitted
another day, leave a real trace some tens of mN off zero at rest), fills their gaps (NaN) by
linear interpolation in time (counted: :func:`twinmode.trace_checks.fill_gaps`) and filters
them by the paper's moving average of 20 samples (:func:`twin.sensor.moving_average`) unless
``filtered=False``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from common.files import open_hdf5
from learn.features import PAPER_CHANNELS, PAPER_RATE_HZ, check_rate
from twinmode.session import SESSION_FORMAT
from twinmode.trace_checks import check_channels, check_time, check_traces, fill_gaps
from twinmode.trace_metrics import rezero

#: The paper's moving average (III-C, Fig. 10), samples: twin.sensor.BarometerParams.
FILTER_WINDOW = 20

_DATASETS = ("t", "real/raw", "predicted/raw", "taxels/used_channels",
             "taxels/calibration_slope", "taxels/calibration_intercept")


class SessionError(ValueError):
    """A session file that cannot be compared; the message is one line."""


@dataclass
class Session:
    """A session read for comparison: calibrated (N), gap-filled and (optionally) filtered on
    the compared ``channels`` and the ``used_channels`` (which give the offset); the other
    columns are calibrated only (NaN where no sample)."""

    path: str
    t: np.ndarray
    real: np.ndarray
    predicted: np.ndarray
    rate_hz: float
    channels: list[int]
    used_channels: list[int]
    filtered: bool
    real_gaps: dict[int, int] = field(default_factory=dict)
    predicted_gaps: dict[int, int] = field(default_factory=dict)
    #: per stream: its rest samples and whether it was re-zeroed on them
    rest: dict[str, dict] = field(default_factory=dict)

    def info(self) -> dict[str, Any]:
        return {"path": self.path, "filtered": self.filtered, "rest": self.rest,
                "filter_window": FILTER_WINDOW if self.filtered else None,
                "used_channels": self.used_channels,
                "interpolated": {
                    "real_samples": int(sum(self.real_gaps.values())),
                    "predicted_samples": int(sum(self.predicted_gaps.values())),
                    "real_per_channel": {str(c): n for c, n in self.real_gaps.items() if n},
                    "predicted_per_channel": {str(c): n for c, n in self.predicted_gaps.items()
                                              if n}}}


def _read(f: Any, name: str, path: str) -> np.ndarray:
    import h5py

    obj = f.get(name)
    if not isinstance(obj, h5py.Dataset):
        raise SessionError(f"{path}: not a complete session file: /{name} is missing")
    try:
        return np.asarray(obj[()], dtype=float)
    except (TypeError, ValueError):
        raise SessionError(f"{path}: /{name} is not numeric") from None


def load_session(path: str | os.PathLike[str], channels: Sequence[int] | None = None,
                 filtered: bool = True) -> Session:
    """Read and check a session file (layout: module docstring), calibrate both streams, fill
    their gaps and filter them (the paper's moving average of 20 samples, unless
    ``filtered=False``) on ``channels`` (0-based; default the file's used channels) and the
    used channels (the offset is found on those, whichever are compared). Raises
    :class:`SessionError` (one line) for anything that cannot be compared."""
    import h5py

    from twin.sensor import moving_average

    p = str(path)
    with open_hdf5(p, SessionError) as f:
        kind = f.attrs.get("format")
        kind = kind.decode() if isinstance(kind, bytes) else kind
        if kind != SESSION_FORMAT:
            raise SessionError(f"{p}: an HDF5 file but not an E-TRoll session (format "
                               f"{kind!r}, expected {SESSION_FORMAT!r})")
        rate = f.attrs.get("rate_hz")
        try:
            rate = check_rate(float(rate))
        except (TypeError, ValueError):
            raise SessionError(f"{p}: rate_hz attribute must be a number > 0 (Hz), got "
                               f"{rate!r}") from None
        missing = [n for n in _DATASETS if not isinstance(f.get(n), h5py.Dataset)]
        if missing:
            raise SessionError(f"{p}: not a complete session file: missing "
                               f"{', '.join('/' + n for n in missing)}")
        t, real_raw, pred_raw, used, slope, intercept = (_read(f, n, p) for n in _DATASETS)
    if real_raw.ndim != 2:
        raise SessionError(f"{p}: /real/raw must be (T, C), got shape {real_raw.shape}")
    n, c = real_raw.shape
    shapes = {"t": (t.shape, (n,)), "predicted/raw": (pred_raw.shape, (n, c)),
              "taxels/calibration_slope": (slope.shape, (c,)),
              "taxels/calibration_intercept": (intercept.shape, (c,))}
    for name, (got, want) in shapes.items():
        if got != want:
            raise SessionError(f"{p}: /{name} has shape {got}, but /real/raw {real_raw.shape} "
                               f"needs {want}")
    if used.ndim != 1:
        raise SessionError(f"{p}: /taxels/used_channels must be 1-D, got shape {used.shape}")
    try:
        check_time(t, rate, n)
        used_list = check_channels(used, c)
    except ValueError as e:
        raise SessionError(f"{p}: {e}") from None
    try:
        ch = used_list if channels is None else check_channels(channels, c)
    except ValueError as e:
        raise SessionError(str(e)) from None
    if not (np.isfinite(slope).all() and np.isfinite(intercept).all()) or (slope == 0).any():
        raise SessionError(f"{p}: the calibration must be finite with non-zero slopes")
    real = (real_raw - intercept) / slope
    pred = (pred_raw - intercept) / slope
    rest = {}
    for name, x in (("real", real), ("predicted", pred)):
        zeroed, off, count = rezero(x)
        x[:] = zeroed
        rest[name] = {"samples": count, "rezeroed": off is not None}
    gaps = {}
    work = sorted(set(ch) | set(used_list))
    for name, x in (("real", real), ("predicted", pred)):
        try:
            filled, counts = fill_gaps(t, x[:, work], work)
        except ValueError as e:
            raise SessionError(f"{p}: /{name}/raw {e}") from None
        x[:, work] = moving_average(filled, FILTER_WINDOW) if filtered else filled
        gaps[name] = {cc: int(k) for cc, k in zip(work, counts, strict=True)}
    return Session(path=p, t=t, real=real, predicted=pred, rate_hz=rate, channels=ch,
                   used_channels=used_list, filtered=bool(filtered),
                   real_gaps=gaps["real"], predicted_gaps=gaps["predicted"], rest=rest)


def write_session(path: str | os.PathLike[str], t_s: ArrayLike, real_raw_pa: ArrayLike,
                  predicted_raw_pa: ArrayLike, calibration_slope: ArrayLike,
                  calibration_intercept: ArrayLike, used_channels: Sequence[int] = PAPER_CHANNELS,
                  rate_hz: float = PAPER_RATE_HZ, force: bool = True) -> Path:
    """Write a session file (layout: module docstring) atomically; ValueError for shapes that
    disagree. NaN in ``real_raw_pa`` marks samples the real stream did not deliver."""
    from common.files import write_hdf5_atomically

    rate = check_rate(rate_hz)
    t = np.asarray(t_s, dtype=float)
    real, pred = check_traces(real_raw_pa, predicted_raw_pa)
    slope = np.asarray(calibration_slope, dtype=float)
    icpt = np.asarray(calibration_intercept, dtype=float)
    n, c = real.shape
    if t.shape != (n,) or slope.shape != (c,) or icpt.shape != (c,):
        raise ValueError(f"shapes disagree: t {t.shape}, raw {real.shape}, slope {slope.shape}, "
                         f"intercept {icpt.shape}")
    used = np.asarray(check_channels(used_channels, c), dtype=np.int8)

    def ds(f: Any, name: str, data: np.ndarray, unit: str, doc: str) -> None:
        d = f.create_dataset(name, data=data, compression="gzip", compression_opts=4,
                             shuffle=True)
        d.attrs["unit"] = unit
        d.attrs["doc"] = doc

    def fill(f: Any) -> None:
        from common import __version__

        f.attrs["format"] = SESSION_FORMAT
        f.attrs["rate_hz"] = rate
        f.attrs["package_version"] = __version__
        ds(f, "t", t, "s", "session time of each tick")
        ds(f, "real/raw", real, "Pa", "absolute, as the real sensor streamed it (NaN: no sample)")
        ds(f, "predicted/raw", pred, "Pa", "what the twin predicted, causally, tick by tick")
        ds(f, "taxels/used_channels", used, "1", "0-based channels the paper used")
        ds(f, "taxels/calibration_slope", slope, "Pa/N", "calibrated = (raw - intercept) / slope")
        ds(f, "taxels/calibration_intercept", icpt, "Pa", "per-taxel fit")

    return write_hdf5_atomically(path, fill, force=force)
