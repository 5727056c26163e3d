"""The gap between the real and the predicted taxel traces of one twin session.

The session is read by :func:`twinmode.compare_io.load_session` (calibrated, re-zeroed on its
rest, gap-filled and filtered); :func:`compare_traces` then reports, on the compared channels:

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
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.signal import argrelmax, correlate, correlation_lags

from learn.features import check_rate, peak_features
from twinmode.compare_io import Session, SessionError, load_session
from twinmode.trace_checks import MIN_SAMPLES, check_channels, check_time, check_traces
from twinmode.trace_metrics import loaded, nrmse

OFFSET_CONVENTION = "positive: the real stream lags the predicted one (real[n] ~ predicted[n - k])"
METRICS = ("r", "nrmse", "peak_time_error_s", "amplitude_ratio", "width_ratio")
#: The default bound of the lag search, s (module docstring).
MAX_LAG_S = 1.0
#: An alignment is ambiguous when a second correlation peak this far from the best ...
AMBIGUOUS_SEPARATION_S = 0.2
#: ... comes within this fraction of it.
AMBIGUOUS_FRACTION = 0.02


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


def aligned(n: int, lag: int) -> tuple[slice, slice]:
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
    must be finite (fill NaN first: :func:`twinmode.trace_checks.fill_gaps`). ``max_lag_s``:
    the largest offset searched (default ``MAX_LAG_S``); ``offset_channels``: the channels
    summed to find it (default ``channels``; :func:`compare_session` uses the session's used
    channels).

    Returns a dict: ``samples``, ``rate_hz``, ``channels``, ``offset`` (``samples``, ``s``,
    ``correlation``, ``max_lag_samples``, ``convention``), ``overlap_samples``,
    ``per_channel`` (one dict per channel: ``channel``, ``taxel``, ``loaded``, the
    :data:`METRICS`, ``real_peaks``, ``predicted_peaks``, ``peaks``: the matched pairs),
    ``loaded_channels`` and ``not_loaded``, and ``median`` (the :data:`METRICS` and
    ``abs_peak_time_error_s`` over the loaded channels). Raises ValueError for a
    rate not > 0, shapes that disagree, channels out of range, NaN or inf in a compared
    channel, fewer than :data:`MIN_SAMPLES` samples, and ``t`` not increasing at ``rate_hz``."""
    rate = check_rate(rate_hz)
    real, pred = check_traces(real_cal, predicted_cal)
    n = real.shape[0]
    t = check_time(t, rate, n)
    ch = check_channels(channels, real.shape[1])
    och = ch if offset_channels is None else check_channels(offset_channels, real.shape[1])
    both = sorted(set(ch) | set(och))
    for name, x in (("real", real), ("predicted", pred)):
        bad = ~np.isfinite(x[:, both])
        if bad.any():
            s, c = np.argwhere(bad)[0]
            raise ValueError(f"{name} trace is {x[s, both[c]]} at sample {s} of channel "
                             f"{both[c]} (fill gaps first: twinmode.trace_checks.fill_gaps)")
    if max_lag_s is None:
        max_lag_s = MAX_LAG_S
    if not (isinstance(max_lag_s, int | float) and math.isfinite(max_lag_s) and max_lag_s >= 0):
        raise ValueError(f"max_lag_s must be a finite number >= 0, got {max_lag_s!r}")
    max_lag = min(int(round(max_lag_s * rate)), n - 2)
    lag, corr, ambiguous = time_offset(real[:, och].sum(axis=1), pred[:, och].sum(axis=1),
                                       max_lag, int(round(AMBIGUOUS_SEPARATION_S * rate)))
    rs, ps = aligned(n, lag)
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



# ---------------------------------------------------------------------------- sessions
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
