"""How well one taxel trace matches another: the definitions every report of twin mode uses
(``etroll compare``, ``etroll calibrate``, the report), so that one name means one number.

- A channel is *loaded* when its real calibrated trace spans at least ``LOADED_N`` (Table II's
  0.05-unit peak threshold): a taxel the object never pressed has nothing to agree with, and its
  r (of noise against noise) and NRMSE (of noise over noise) are reported apart, never in a
  median.
- NRMSE of a channel: the RMSE between the real and the predicted trace over the compared
  samples, divided by the range (max - min) of that channel's real trace. Unit-free, so Pa or N
  give the same figure.
- Channels are numbered from 0 in files and JSON (``channel``) and shown to people as taxels
  from 1 at the finger base (``taxel`` = channel + 1), as the paper's Figs. 10-12 count them.
- Rest: the samples before the strip first feels the object (every channel within
  ``LOADED_N`` of its first sample); a stream is re-zeroed on its own rest (the median), as a
  barometer reads absolute pressure and its baseline moves between sessions.
"""

from __future__ import annotations

import warnings

import numpy as np
from numpy.typing import ArrayLike

#: Table II: a peak starts at 0.05 units (N here); a trace spanning less holds no contact.
LOADED_N = 0.05
#: The fewest rest samples a re-zeroing needs.
MIN_REST_SAMPLES = 5


def taxel_name(channel: int) -> str:
    """How a channel is shown to people: 'taxel N', counted from 1 at the finger base."""
    return f"taxel {int(channel) + 1}"


def loaded(real: ArrayLike, threshold_n: float = LOADED_N) -> np.ndarray:
    """Which channels (columns of the real calibrated trace (T, C), N) were loaded: (C,) bool.
    NaN samples are ignored; a channel with no finite sample is not loaded."""
    x = np.asarray(real, dtype=float)
    x = x[:, None] if x.ndim == 1 else x
    with warnings.catch_warnings():  # an all-NaN channel: NaN span, not loaded
        warnings.simplefilter("ignore", RuntimeWarning)
        span = np.nanmax(x, axis=0) - np.nanmin(x, axis=0)
    return np.nan_to_num(span, nan=0.0) >= threshold_n


def nrmse(real: ArrayLike, predicted: ArrayLike) -> np.ndarray:
    """Per channel (C,): RMSE(real - predicted) / range(real) over the samples where both are
    finite; NaN for a channel whose real trace is flat or has no finite sample."""
    r = np.asarray(real, dtype=float)
    p = np.asarray(predicted, dtype=float)
    r = r[:, None] if r.ndim == 1 else r
    p = p[:, None] if p.ndim == 1 else p
    if r.shape != p.shape:
        raise ValueError(f"real {r.shape} and predicted {p.shape} traces disagree")
    out = np.full(r.shape[1], np.nan)
    for c in range(r.shape[1]):
        ok = np.isfinite(r[:, c]) & np.isfinite(p[:, c])
        if not ok.any():
            continue
        span = float(np.ptp(r[ok, c]))
        if span > 0:
            out[c] = float(np.sqrt(np.mean((r[ok, c] - p[ok, c]) ** 2))) / span
    return out


def rest_samples(x: ArrayLike, threshold_n: float = LOADED_N) -> int:
    """How many leading samples of a calibrated trace (T, C), N, are at rest: before the first
    sample on which any channel is more than ``threshold_n`` from its first finite value.
    Rows with NaN count as rest only while nothing has been seen yet."""
    a = np.asarray(x, dtype=float)
    a = a[:, None] if a.ndim == 1 else a
    ok = np.isfinite(a).all(axis=1)
    if not ok.any():
        return 0
    first = a[int(np.argmax(ok))]
    with np.errstate(invalid="ignore"):
        moved = ok & (np.abs(a - first) > threshold_n).any(axis=1)
    return int(np.argmax(moved)) if moved.any() else a.shape[0]


def rezero(x: ArrayLike, threshold_n: float = LOADED_N) -> tuple[np.ndarray, np.ndarray | None,
                                                                 int]:
    """A calibrated trace (T, C), N, less each channel's median over its own rest samples.
    Returns (re-zeroed trace, offsets (C,) N or None when the trace has fewer than
    ``MIN_REST_SAMPLES`` rest samples, which is then returned as it was, rest count)."""
    a = np.array(x, dtype=float)
    n = rest_samples(a, threshold_n)
    if n < MIN_REST_SAMPLES:
        return a, None, n
    off = np.nanmedian(a[:n], axis=0)  # the median: an approaching load's first mN are few
    off = np.where(np.isfinite(off), off, 0.0)
    return a - off, off, n
