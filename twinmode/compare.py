"""The gap between the real and the predicted taxel traces of one twin session.

A session file (HDF5, read with h5py; :func:`write_session` writes one)::

    /                       attrs: format = "etroll-session", rate_hz (45.0)
    /t                      (T,)    s
    /real/raw               (T, C)  Pa  absolute, as the real sensor streamed it (NaN: no sample)
    /predicted/raw          (T, C)  Pa  what the twin predicted, causally, tick by tick
    /taxels/used_channels   (K,)    0-based channels the paper used
    /taxels/calibration_slope, /taxels/calibration_intercept   (C,)  Pa/N, Pa

Both streams are calibrated with the session's calibration ((raw - intercept) / slope, N), their
gaps (NaN) filled by linear interpolation in time (counted), and filtered by the paper's moving
average of 20 samples (:func:`twin.sensor.moving_average`) unless ``filtered=False``.

:func:`compare_traces` then reports, on the compared channels:

* the time offset between the streams: the lag maximising the cross-correlation of the summed
  channels (a session's used channels; mean removed), within +-``MAX_LAG_S`` (1 s: far more
  than the hardware lags, a USB adapter's 16 ms and a tick's state read; ``max_lag_s`` widens
  it); positive = the real stream lags the predicted one (real[n] ~ predicted[n - lag]). An
  alignment is *ambiguous* when its best lag sits on the bound, or when another peak of the
  correlation, more than 0.2 s away, comes within 2 % of it; it is then said, not silently
  used. Everything else is computed on the overlap after shifting by it;
* per channel: Pearson r, the NRMSE (twinmode.trace_metrics: RMSE / range of the real trace), and
  from the
  Table II peak features (:func:`learn.features.peak_features`) of both traces, each real peak
  matched to the nearest predicted peak in time: the peak-time error (real - predicted, s,
  after the shift), and the amplitude and width ratios (real / predicted), averaged over the
  channel's matched peaks; NaN when the channel has no peak in the real or the predicted trace;
* the medians of those over the *loaded* channels (twinmode.trace_metrics: the real trace spans
  at least 0.05 N; NaN ignored); the others are listed apart (``not_loaded``).

:func:`load_session` re-zeroes each stream on its own rest samples (the ticks before the strip
first feels the object): a barometer reads absolute pressure, so the session's calibration
intercepts, fitted another day, leave a real trace some tens of mN off zero at rest.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.signal import argrelmax, correlate, correlation_lags

from common.files import open_hdf5
from learn.features import PAPER_CHANNELS, PAPER_RATE_HZ, check_rate, peak_features
from twinmode.trace_metrics import loaded, nrmse, rezero, taxel_name

SESSION_FORMAT = "etroll-session"
#: The paper's moving average (III-C, Fig. 10), samples: twin.sensor.BarometerParams.
FILTER_WINDOW = 20
#: The fewest samples a comparison needs (a correlation on the overlap of at least two).
MIN_SAMPLES = 3
#: /t's mean step may differ from 1 / rate_hz by this fraction before the file is refused.
RATE_TOLERANCE = 0.05
OFFSET_CONVENTION = "positive: the real stream lags the predicted one (real[n] ~ predicted[n - k])"
METRICS = ("r", "nrmse", "peak_time_error_s", "amplitude_ratio", "width_ratio")
#: The default bound of the lag search, s (module docstring).
MAX_LAG_S = 1.0
#: An alignment is ambiguous when a second correlation peak this far from the best ...
AMBIGUOUS_SEPARATION_S = 0.2
#: ... comes within this fraction of it.
AMBIGUOUS_FRACTION = 0.02

_DATASETS = ("t", "real/raw", "predicted/raw", "taxels/used_channels",
             "taxels/calibration_slope", "taxels/calibration_intercept")


class SessionError(ValueError):
    """A session file that cannot be compared; the message is one line."""


# ---------------------------------------------------------------------------- validation
def _check_time(t: ArrayLike, rate_hz: float, n: int | None = None) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t must be 1-D (T,), got shape {t.shape}")
    if n is not None and t.size != n:
        raise ValueError(f"t has {t.size} samples but the traces have {n}")
    if t.size < MIN_SAMPLES:
        raise ValueError(f"need at least {MIN_SAMPLES} samples, got {t.size}")
    if not np.isfinite(t).all():
        raise ValueError(f"t is not finite at sample {int(np.flatnonzero(~np.isfinite(t))[0])}")
    step = np.diff(t)
    if (step <= 0).any():
        bad = int(np.flatnonzero(step <= 0)[0]) + 1
        raise ValueError(f"t is not strictly increasing (at sample {bad})")
    mean = float(t[-1] - t[0]) / (t.size - 1)  # the mean: a tick clock may jitter
    if abs(mean * rate_hz - 1.0) > RATE_TOLERANCE:
        raise ValueError(f"t steps by {mean:.4g} s on average but the rate is {rate_hz:g} Hz "
                         f"({1 / rate_hz:.4g} s)")
    return t


def _check_channels(channels: Sequence[int] | ArrayLike, n_channels: int) -> list[int]:
    ch = np.asarray(channels)
    if ch.ndim != 1 or ch.size == 0:
        raise ValueError(f"channels must be a non-empty list of channel numbers, got {channels!r}")
    if ch.dtype.kind not in "iuf" or (ch.dtype.kind == "f" and not np.all(ch == np.round(ch))):
        raise ValueError(f"channels must be whole numbers, got {channels!r}")
    out = [int(c) for c in ch]
    bad = [c for c in out if not 0 <= c < n_channels]
    if bad:
        raise ValueError(f"channel {bad[0]} is not among the {n_channels} channels "
                         f"(0-based, 0 to {n_channels - 1})")
    if len(set(out)) != len(out):
        raise ValueError(f"channels repeat: {out}")
    return out


def _check_traces(real: ArrayLike, predicted: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(real, dtype=float)
    p = np.asarray(predicted, dtype=float)
    r = r[:, None] if r.ndim == 1 else r
    p = p[:, None] if p.ndim == 1 else p
    if r.ndim != 2:
        raise ValueError(f"real trace must be (T samples, C channels), got shape {r.shape}")
    if p.shape != r.shape:
        raise ValueError(f"predicted trace {p.shape} and real trace {r.shape} disagree")
    return r, p


def fill_gaps(t: ArrayLike, x: ArrayLike, names: Sequence[int] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Fill the NaN samples of each channel of ``x`` (T, C) by linear interpolation in time
    ``t`` (T,), holding the first/last finite value before/after them. Returns (filled (T, C),
    samples filled per channel (C,)). ValueError for a channel without a finite sample or with
    an infinite one (named by ``names[column]``, default its column)."""
    t = np.asarray(t, dtype=float)
    x = np.array(x, dtype=float)
    one = x.ndim == 1
    x = x[:, None] if one else x
    if x.ndim != 2 or x.shape[0] != t.size:
        raise ValueError(f"trace {x.shape} does not match t ({t.size} samples)")
    names = list(range(x.shape[1])) if names is None else list(names)
    if np.isinf(x).any():
        s, c = np.argwhere(np.isinf(x))[0]
        raise ValueError(f"channel {names[c]} is infinite at sample {s}")
    gaps = np.isnan(x)
    counts = gaps.sum(axis=0)
    for c in np.flatnonzero(counts):
        ok = ~gaps[:, c]
        if not ok.any():
            raise ValueError(f"channel {names[c]} has no sample (all NaN)")
        x[gaps[:, c], c] = np.interp(t[gaps[:, c]], t[ok], x[ok, c])
    return (x[:, 0] if one else x), counts


# ---------------------------------------------------------------------------- metrics
def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    if den == 0.0 or not math.isfinite(den):
        return math.nan
    return float(np.clip((a @ b) / den, -1.0, 1.0))


def time_offset(real_sum: ArrayLike, predicted_sum: ArrayLike, max_lag: int | None = None,
                separation: int | None = None) -> tuple[int, float, str | None]:
    """The lag (samples) maximising the cross-correlation of two equally long 1-D signals, mean
    removed, within ``|lag| <= max_lag`` (default half their length); positive = ``real_sum``
    lags ``predicted_sum``. Returns (lag, normalised correlation at it: NaN, lag 0, for a
    constant signal, why the alignment is ambiguous or None): ambiguous when the best lag is on
    the bound (a wider search may find a better one), or when another local maximum at least
    ``separation`` samples away (default a tenth of the bound) comes within
    ``AMBIGUOUS_FRACTION`` of the best."""
    a = np.asarray(real_sum, dtype=float)
    b = np.asarray(predicted_sum, dtype=float)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(f"signals must be 1-D and equally long, got {a.shape} and {b.shape}")
    a = a - a.mean()
    b = b - b.mean()
    n = a.size
    max_lag = n // 2 if max_lag is None else int(max_lag)
    den = math.sqrt(float(a @ a) * float(b @ b))
    if den == 0.0:
        return 0, math.nan, None
    cc = correlate(a, b, mode="full")
    lags = correlation_lags(n, n, mode="full")
    ok = np.abs(lags) <= max_lag
    cc, lags = cc[ok], lags[ok]
    best = np.flatnonzero(cc >= cc.max() - 1e-12 * den)
    i = best[np.argmin(np.abs(lags[best]))]  # ties: the smallest shift
    why = None
    if max_lag > 0 and abs(int(lags[i])) == max_lag:
        why = f"the best lag is the search's bound ({max_lag} samples)"
    else:
        sep = max(1, max_lag // 10) if separation is None else int(separation)
        peaks = argrelmax(cc)[0]
        rivals = peaks[(np.abs(lags[peaks] - lags[i]) >= sep)
                       & (cc[peaks] >= (1.0 - AMBIGUOUS_FRACTION) * cc[i])]
        if cc[i] > 0 and rivals.size:
            j = rivals[np.argmax(cc[rivals])]
            why = (f"a lag of {int(lags[j]):+d} samples correlates within "
                   f"{AMBIGUOUS_FRACTION:.0%} as well")
    return int(lags[i]), float(cc[i] / den), why


def _aligned(n: int, lag: int) -> tuple[slice, slice]:
    """Slices (real, predicted) of the overlap after shifting by ``lag``."""
    if lag >= 0:
        return slice(lag, n), slice(0, n - lag)
    return slice(0, n + lag), slice(-lag, n)


def _match_peaks(fr: np.ndarray, fp: np.ndarray, t_real: np.ndarray, t_pred: np.ndarray,
                 rate: float) -> list[dict[str, float]]:
    """Each real peak (rows of (n_peaks, 4) features with amplitude > 0) with the predicted
    peak nearest in time; ``t_real``, ``t_pred``: the session times of the aligned traces."""

    def at(times: np.ndarray, ttp: float) -> float:
        return float(times[min(int(round(ttp * rate)), times.size - 1)])

    real = fr[fr[:, 0] > 0]
    pred = fp[fp[:, 0] > 0]
    if not len(real) or not len(pred):
        return []
    pairs = []
    for pk in real:
        q = pred[int(np.argmin(np.abs(pred[:, 1] - pk[1])))]
        pairs.append({
            "real_time_s": at(t_real, pk[1]),
            "predicted_time_s": at(t_pred, q[1]),
            "time_error_s": float(pk[1] - q[1]),
            "real_amplitude": float(pk[0]), "predicted_amplitude": float(q[0]),
            "amplitude_ratio": float(pk[0] / q[0]),
            "real_width_s": float(pk[2]), "predicted_width_s": float(q[2]),
            "width_ratio": float(pk[2] / q[2]),
        })
    return pairs


def _nanmedian(values: list[float]) -> float:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def compare_traces(t: ArrayLike, real_cal: ArrayLike, predicted_cal: ArrayLike,
                   rate_hz: float, channels: Sequence[int], *, n_peaks: int = 2,
                   method: str = "paper", max_lag_s: float | None = None,
                   offset_channels: Sequence[int] | None = None) -> dict[str, Any]:
    """Compare a real and a predicted calibrated trace (T, C), N, sampled at ``rate_hz`` on the
    times ``t`` (T,), s, on the 0-based ``channels`` (see the module docstring for the
    metrics). The traces are used as given (already filtered or not); the compared channels
    must be finite (fill NaN first: :func:`fill_gaps`). ``max_lag_s``: the largest offset
    searched (default ``MAX_LAG_S``); ``offset_channels``: the channels summed to find it
    (default ``channels``; :func:`compare_session` uses the session's used channels).

    Returns a dict: ``samples``, ``rate_hz``, ``channels``, ``offset`` (``samples``, ``s``,
    ``correlation``, ``max_lag_samples``, ``convention``), ``overlap_samples``,
    ``per_channel`` (one dict per channel: ``channel``, ``taxel``, ``loaded``, the
    :data:`METRICS`, ``real_peaks``, ``predicted_peaks``, ``peaks``: the matched pairs),
    ``loaded_channels`` and ``not_loaded``, and ``median`` (the :data:`METRICS` and
    ``abs_peak_time_error_s`` over the loaded channels). Raises ValueError for a
    rate not > 0, shapes that disagree, channels out of range, NaN or inf in a compared
    channel, fewer than :data:`MIN_SAMPLES` samples, and ``t`` not increasing at ``rate_hz``."""
    rate = check_rate(rate_hz)
    real, pred = _check_traces(real_cal, predicted_cal)
    n = real.shape[0]
    t = _check_time(t, rate, n)
    ch = _check_channels(channels, real.shape[1])
    och = ch if offset_channels is None else _check_channels(offset_channels, real.shape[1])
    both = sorted(set(ch) | set(och))
    for name, x in (("real", real), ("predicted", pred)):
        bad = ~np.isfinite(x[:, both])
        if bad.any():
            s, c = np.argwhere(bad)[0]
            raise ValueError(f"{name} trace is {x[s, both[c]]} at sample {s} of channel "
                             f"{both[c]} (fill gaps first: twinmode.compare.fill_gaps)")
    if max_lag_s is None:
        max_lag_s = MAX_LAG_S
    if not (isinstance(max_lag_s, int | float) and math.isfinite(max_lag_s) and max_lag_s >= 0):
        raise ValueError(f"max_lag_s must be a finite number >= 0, got {max_lag_s!r}")
    max_lag = min(int(round(max_lag_s * rate)), n - 2)
    lag, corr, ambiguous = time_offset(real[:, och].sum(axis=1), pred[:, och].sum(axis=1),
                                       max_lag, int(round(AMBIGUOUS_SEPARATION_S * rate)))
    rs, ps = _aligned(n, lag)
    ra, pa = real[rs][:, ch], pred[ps][:, ch]
    # one channel at a time: a short overlap may have fewer samples than channels
    fr = [peak_features(ra[:, k], rate, n_peaks, method)[0] for k in range(len(ch))]
    fp = [peak_features(pa[:, k], rate, n_peaks, method)[0] for k in range(len(ch))]
    rows = []
    errors = nrmse(ra, pa)
    is_loaded = loaded(ra)
    for k, c in enumerate(ch):
        x, y = ra[:, k], pa[:, k]
        rmse = math.sqrt(float(np.mean((x - y) ** 2)))
        pairs = _match_peaks(fr[k], fp[k], t[rs], t[ps], rate)

        def mean_of(key: str, pairs: list[dict[str, float]] = pairs) -> float:
            return float(np.mean([p[key] for p in pairs])) if pairs else math.nan

        rows.append({
            "channel": c, "taxel": c + 1, "loaded": bool(is_loaded[k]),
            "r": _pearson(x, y),
            "nrmse": float(errors[k]),
            "rmse": rmse,
            "peak_time_error_s": mean_of("time_error_s"),
            "amplitude_ratio": mean_of("amplitude_ratio"),
            "width_ratio": mean_of("width_ratio"),
            "real_peaks": int((fr[k][:, 0] > 0).sum()),
            "predicted_peaks": int((fp[k][:, 0] > 0).sum()),
            "peaks": pairs,
        })
    scored = [row for row in rows if row["loaded"]]
    median = {m: _nanmedian([row[m] for row in scored]) for m in METRICS}
    median["abs_peak_time_error_s"] = _nanmedian([abs(row["peak_time_error_s"])
                                                  for row in scored])
    return {
        "samples": n, "rate_hz": rate, "channels": ch,
        "offset": {"samples": lag, "s": lag / rate, "correlation": corr,
                   "max_lag_samples": max_lag, "max_lag_s": max_lag / rate, "channels": och,
                   "ambiguous": ambiguous, "convention": OFFSET_CONVENTION},
        "loaded_channels": [row["channel"] for row in scored],
        "not_loaded": [row["channel"] for row in rows if not row["loaded"]],
        "overlap_samples": n - abs(lag),
        "peak_method": method, "n_peaks": n_peaks,
        "per_channel": rows,
        "median": median,
    }


# ---------------------------------------------------------------------------- session files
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
        _check_time(t, rate, n)
        used_list = _check_channels(used, c)
    except ValueError as e:
        raise SessionError(f"{p}: {e}") from None
    try:
        ch = used_list if channels is None else _check_channels(channels, c)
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


def compare_session(path: str | os.PathLike[str], channels: Sequence[int] | None = None,
                    filtered: bool = True, max_lag_s: float | None = None) -> dict[str, Any]:
    """:func:`compare_traces` on a session file's real and predicted streams (read by
    :func:`load_session`), with ``session`` (path, filtering, interpolated gap counts) added.
    Raises :class:`SessionError` (a ValueError) for a file that cannot be compared."""
    s = load_session(path, channels, filtered)
    out = compare_traces(s.t, s.real, s.predicted, s.rate_hz, s.channels,
                         offset_channels=s.used_channels, max_lag_s=max_lag_s)
    out["session"] = s.info()
    return out


def noise_floor(session: Session, other: Session, max_lag_s: float | None = None
                ) -> dict[str, Any]:
    """The figures two sessions of the same hand and object give each other: ``session``'s
    real stream compared with ``other``'s real stream as :func:`compare_traces` compares it
    with the twin's (the same alignment search, over the shorter session's length). A twin
    whose figures reach these is as close to the real hand as the hand is to itself on
    another run: no parameter can do better. Raises :class:`SessionError` for sessions that
    cannot be set side by side (another rate, strip or set of used channels)."""
    if other.rate_hz != session.rate_hz:
        raise SessionError(f"{other.path}: {other.rate_hz:g} Hz, but {session.path} is at "
                           f"{session.rate_hz:g} Hz: a noise floor needs the same rate")
    if other.real.shape[1] != session.real.shape[1] or \
            other.used_channels != session.used_channels:
        raise SessionError(f"{other.path}: another strip (channels or used channels differ "
                           f"from {session.path})")
    missing = [c for c in session.channels if c not in other.channels]
    if missing:
        raise SessionError(f"{other.path}: read without channels {missing}")
    n = min(session.t.size, other.t.size)
    if n < MIN_SAMPLES:
        raise SessionError(f"{other.path}: too short for a noise floor ({other.t.size} ticks)")
    out = compare_traces(session.t[:n], session.real[:n], other.real[:n], session.rate_hz,
                         session.channels, offset_channels=session.used_channels,
                         max_lag_s=max_lag_s)
    out["session"] = other.path
    return out


def with_floor(result: dict[str, Any], floor: dict[str, Any]) -> dict[str, Any]:
    """A :func:`compare_traces` result with its :func:`noise_floor` beside it: each channel's
    ``floor_r`` and ``floor_nrmse``, and ``floor`` (the other session, its offset, and the
    floor's medians over the channels the result's own medians count). Returns ``result``."""
    by_channel = {row["channel"]: row for row in floor["per_channel"]}
    for row in result["per_channel"]:
        row["floor_r"] = by_channel[row["channel"]]["r"]
        row["floor_nrmse"] = by_channel[row["channel"]]["nrmse"]
    counted = [by_channel[c] for c in result["loaded_channels"]]
    result["floor"] = {"session": floor["session"], "offset_s": floor["offset"]["s"],
                       "median": {m: _nanmedian([row[m] for row in counted])
                                  for m in ("r", "nrmse")}}
    return result


def write_session(path: str | os.PathLike[str], t_s: ArrayLike, real_raw_pa: ArrayLike,
                  predicted_raw_pa: ArrayLike, calibration_slope: ArrayLike,
                  calibration_intercept: ArrayLike, used_channels: Sequence[int] = PAPER_CHANNELS,
                  rate_hz: float = PAPER_RATE_HZ, force: bool = True) -> Path:
    """Write a session file (layout: module docstring) atomically; ValueError for shapes that
    disagree. NaN in ``real_raw_pa`` marks samples the real stream did not deliver."""
    from common.files import write_hdf5_atomically

    rate = check_rate(rate_hz)
    t = np.asarray(t_s, dtype=float)
    real, pred = _check_traces(real_raw_pa, predicted_raw_pa)
    slope = np.asarray(calibration_slope, dtype=float)
    icpt = np.asarray(calibration_intercept, dtype=float)
    n, c = real.shape
    if t.shape != (n,) or slope.shape != (c,) or icpt.shape != (c,):
        raise ValueError(f"shapes disagree: t {t.shape}, raw {real.shape}, slope {slope.shape}, "
                         f"intercept {icpt.shape}")
    used = np.asarray(_check_channels(used_channels, c), dtype=np.int8)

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


# ---------------------------------------------------------------------------- figure
#: The smallest force span of a small multiple, N (Table II's 0.05-unit threshold): a channel
#: without contact is drawn flat, not as its noise magnified.
MIN_PLOT_SPAN_N = 0.05


def _fmt(x: float, digits: int) -> str:
    return f"{x:.{digits}f}" if math.isfinite(x) else "-"


def compare_figure(session: Session, result: dict[str, Any], path: str | os.PathLike[str],
                   force: bool = True) -> None:
    """Small multiples of the compared channels (real and predicted, shifted by the offset,
    against the real stream's time) above the two heatmaps (channels x time) on one colour
    scale; PNG, written atomically (twin.plots.save_figure)."""
    import matplotlib.pyplot as plt

    from twin.plots import save_figure

    ch = result["channels"]
    lag = int(result["offset"]["samples"])
    rs, ps = _aligned(session.t.size, lag)
    t = session.t[rs]
    real = session.real[rs][:, ch]
    pred = session.predicted[ps][:, ch]
    k = len(ch)
    ncols = min(5, k)
    nrows = math.ceil(k / ncols)
    fig = plt.figure(figsize=(2.7 * ncols + 1.0, 1.9 * nrows + 3.6), layout="constrained")
    grid = fig.add_gridspec(2, 1, height_ratios=[1.9 * nrows, 3.0])
    top = grid[0].subgridspec(nrows, ncols)
    rows = {row["channel"]: row for row in result["per_channel"]}
    first = None
    for i, c in enumerate(ch):
        ax = fig.add_subplot(top[i // ncols, i % ncols], sharex=first)
        first = first or ax
        ax.plot(t, real[:, i], color="tab:blue", lw=1.2, label="real")
        ax.plot(t, pred[:, i], color="tab:orange", lw=1.2, ls="--", label="predicted (shifted)")
        r, e = rows[c]["r"], rows[c]["nrmse"]
        note = "" if rows[c]["loaded"] else " (not loaded)"
        ax.set_title(f"{taxel_name(c)}: r {_fmt(r, 3)}, NRMSE {_fmt(e, 3)}{note}", fontsize=8.5)
        y0, y1 = ax.get_ylim()
        if y1 - y0 < MIN_PLOT_SPAN_N:  # a channel without contact: its noise looks flat
            mid = 0.5 * (y0 + y1)
            ax.set_ylim(mid - MIN_PLOT_SPAN_N / 2, mid + MIN_PLOT_SPAN_N / 2)
        ax.tick_params(labelsize=7)
        if i % ncols == 0:
            ax.set_ylabel("force (N)", fontsize=8)
        if i // ncols == nrows - 1 or i + ncols >= k:
            ax.set_xlabel("time (s)", fontsize=8)
        ax.grid(alpha=0.3)
    first.legend(fontsize=7, loc="upper left", frameon=False)
    bottom = grid[1].subgridspec(1, 2)
    lo = float(min(real.min(), pred.min()))
    hi = float(max(real.max(), pred.max()))
    hi = hi if hi > lo else lo + 1e-6
    for j, (data, name) in enumerate(((real, "real"), (pred, "predicted (shifted)"))):
        ax = fig.add_subplot(bottom[0, j])
        im = ax.imshow(data.T, aspect="auto", origin="lower", cmap="inferno", vmin=lo, vmax=hi,
                       extent=(t[0], t[-1], -0.5, k - 0.5), interpolation="nearest")
        ax.set_yticks(range(k), [str(c + 1) for c in ch], fontsize=7)
        ax.set_ylabel("taxel (1 = finger base)", fontsize=8)
        ax.set_xlabel("time (s)", fontsize=8)
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    fig.colorbar(im, ax=fig.axes[-2:], label="force (N)", shrink=0.9)
    off = result["offset"]
    how = (f"moving average of {FILTER_WINDOW} samples" if session.filtered else "unfiltered")
    fig.suptitle(f"{Path(session.path).name}: real vs predicted, calibrated, {how}; predicted "
                 f"shifted by {off['s']:+.3f} s ({off['samples']:+d} samples; + = real lags)",
                 fontsize=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # layout warnings on tiny figures
        save_figure(fig, path, force=force)
