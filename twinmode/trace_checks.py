"""The checks every comparison of taxel traces makes on its inputs (``etroll compare``'s
session files and :func:`twinmode.compare.compare_traces`): a time base sampled at the stated
rate, channel numbers within the strip, traces of one shape, and the gaps (NaN) of a stream
filled by linear interpolation in time (:func:`fill_gaps`, counted). Each raises ValueError with
a one-line message.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

#: The fewest samples a comparison needs (a correlation on the overlap of at least two).
MIN_SAMPLES = 3
#: /t's mean step may differ from 1 / rate_hz by this fraction before the file is refused.
RATE_TOLERANCE = 0.05


def check_time(t: ArrayLike, rate_hz: float, n: int | None = None) -> np.ndarray:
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


def check_channels(channels: Sequence[int] | ArrayLike, n_channels: int) -> list[int]:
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


def check_traces(real: ArrayLike, predicted: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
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

