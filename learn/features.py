"""Peak features of the paper's Table II, per channel, and a scikit-learn transformer.

For each channel of a (T, C) trace (calibrated, filtered), a peak is a run of samples above the
threshold max(0.05 units, 20 % of that channel's maximum); its features, in Table II's order:

* ``amplitude``: the maximum reading within the peak;
* ``time_to_peak_s``: the time of that maximum from the start of the procedure;
* ``width_s``: from the first sample above the threshold (start) to the first below it (end);
* ``skewness``: (temporal mid-point - time to peak) / width x 100, mid-point = (start + end) / 2.

Two peaks per channel (the procedure rolls the object over each sensor twice), ten channels:
80 features. The two largest peaks by amplitude are kept, in time order. A missing peak is
encoded as zeros in all four features (amplitude 0 means "no peak": a real peak is above the
threshold, so >= 0.05).

``method="paper"`` is that rule as written. ``method="improved"`` addresses the failure the
paper reports (Fig. 14: one wide peak split in two, or only part of it marked): hysteresis
(a peak starts above the threshold and ends below half of it), runs closer than
``merge_gap_s`` merged, and runs shorter than ``min_width_s`` dropped.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage
from sklearn.base import BaseEstimator, TransformerMixin

from urdf.spec import DEFAULT_GRIPPER

FEATURES = ("amplitude", "time_to_peak_s", "width_s", "skewness")
THRESHOLD_UNITS = 0.05  # Table II note a
THRESHOLD_FRACTION = 0.20  # Table II note a
METHODS = ("paper", "improved")

#: The paper's taxel rate (Hz, III-C) and its middle ten channels: one source, urdf.spec.
PAPER_RATE_HZ = DEFAULT_GRIPPER.taxels.sample_rate_hz
PAPER_CHANNELS = DEFAULT_GRIPPER.taxels.used_channels


@dataclass(frozen=True)
class Peak:
    """One detected peak, sample indices into the trace (end is the first sample below)."""

    start: int
    end: int
    top: int
    amplitude: float

    def features(self, fs: float) -> tuple[float, float, float, float]:
        width = (self.end - self.start) / fs
        ttp = self.top / fs
        mid = 0.5 * (self.start + self.end) / fs
        skew = (mid - ttp) / width * 100.0 if width > 0 else 0.0
        return (self.amplitude, ttp, width, skew)


def check_rate(fs: float) -> float:
    """The sample rate as a float, or ValueError unless it is a finite number > 0 (Hz)."""
    if isinstance(fs, bool) or not isinstance(fs, numbers.Real) or not math.isfinite(fs) \
            or fs <= 0:
        raise ValueError(f"sample rate fs must be a finite number > 0 (Hz), got {fs!r}")
    return float(fs)


def check_trace(trace: ArrayLike) -> np.ndarray:
    """A trace as a float (T, C) array (a 1-D trace is one channel), or ValueError: not 1-D
    or 2-D, no samples, more channels than samples (a (C, T) trace passed transposed), an
    infinite value, or NaN inside a channel's valid part. NaN is padding only before the
    first or after the last finite sample (as :mod:`learn.data` pads short rolls and blanks
    samples outside an analysis window)."""
    x = np.asarray(trace, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"trace must be (T samples, C channels), got shape {x.shape}")
    if x.shape[0] == 0:
        raise ValueError("trace has no samples")
    if x.shape[0] < x.shape[1]:
        raise ValueError(f"trace must be (T samples, C channels), got shape {x.shape}: fewer "
                         f"samples than channels, so probably (C, T); pass trace.T")
    finite = np.isfinite(x)
    if finite.all():
        return x
    if np.isinf(x).any():
        t, c = np.argwhere(np.isinf(x))[0]
        raise ValueError(f"trace is infinite at sample {t} of channel {c}")
    seen_before = np.logical_or.accumulate(finite, axis=0)
    seen_after = np.logical_or.accumulate(finite[::-1], axis=0)[::-1]
    holes = ~finite & seen_before & seen_after
    if holes.any():
        t, c = np.argwhere(holes)[0]
        raise ValueError(f"trace has NaN at sample {t} of channel {c}, inside its valid part "
                         "(NaN is allowed only as padding before or after the samples)")
    return x


def threshold(channel: np.ndarray, units: float = THRESHOLD_UNITS,
              fraction: float = THRESHOLD_FRACTION) -> float:
    """Table II: 0.05 units, or 20 % of the channel's maximum reading, whichever is larger."""
    finite = channel[np.isfinite(channel)]
    peak = float(finite.max()) if finite.size else 0.0
    return max(units, fraction * peak)


def detect_peaks(channel: ArrayLike, fs: float = PAPER_RATE_HZ, method: str = "paper",
                 units: float = THRESHOLD_UNITS, fraction: float = THRESHOLD_FRACTION,
                 merge_gap_s: float = 0.5, min_width_s: float = 0.2,
                 hysteresis: float = 0.5) -> list[Peak]:
    """All peaks of one channel, in time order. NaN (padding, or outside an analysis window)
    counts as below the threshold."""
    fs = check_rate(fs)
    if method not in METHODS:
        raise ValueError(f"unknown peak method {method!r}; choose from {', '.join(METHODS)}")
    x = np.nan_to_num(np.asarray(channel, dtype=float), nan=-np.inf)
    thr = threshold(np.asarray(channel, dtype=float), units, fraction)
    above = x > thr
    if method == "improved":
        low = x > hysteresis * thr
        gap = int(round(merge_gap_s * fs))
        if gap > 0:  # merge runs separated by short dips (closing fills gaps up to 2 * half)
            low = ndimage.binary_closing(low, structure=np.ones(gap + 1, bool)) | low
        labels, n = ndimage.label(low)
        # hysteresis: keep the low-threshold runs that reach the threshold somewhere
        keep = np.zeros(n + 1, bool)
        keep[np.unique(labels[above])] = True
        keep[0] = False
        mask = keep[labels]
    else:
        mask = above
    labels, n = ndimage.label(mask)
    if n == 0:
        return []
    slices = ndimage.find_objects(labels)
    peaks = []
    for sl in slices:
        s, e = sl[0].start, sl[0].stop
        top = s + int(np.argmax(x[s:e]))
        peaks.append(Peak(start=s, end=e, top=top, amplitude=float(x[top])))
    if method == "improved":
        min_len = min_width_s * fs
        peaks = [p for p in peaks if p.end - p.start >= min_len]
    return peaks


def peak_features(trace: ArrayLike, fs: float = PAPER_RATE_HZ, n_peaks: int = 2,
                  method: str = "paper", **detector: float) -> np.ndarray:
    """Table II features of a (T, C) trace (calibrated readings, N; a 1-D trace is one
    channel) sampled at ``fs`` Hz: shape (C, n_peaks, 4), features in Table II's order
    (amplitude, time_to_peak_s, width_s, skewness). The ``n_peaks`` largest peaks of each
    channel, in time order; a missing peak is all zeros.

    Raises ValueError for ``fs`` not a finite number > 0, ``n_peaks`` < 1, an unknown method,
    and a trace that :func:`check_trace` refuses (transposed, infinite, NaN inside the valid
    part; NaN padding before or after is fine)."""
    fs = check_rate(fs)
    if isinstance(n_peaks, bool) or not isinstance(n_peaks, numbers.Integral) or n_peaks < 1:
        raise ValueError(f"n_peaks must be a whole number >= 1, got {n_peaks!r}")
    if method not in METHODS:
        raise ValueError(f"unknown peak method {method!r}; choose from {', '.join(METHODS)}")
    x = check_trace(trace)
    out = np.zeros((x.shape[1], n_peaks, len(FEATURES)))
    for c in range(x.shape[1]):
        peaks = detect_peaks(x[:, c], fs, method, **detector)
        best = sorted(sorted(peaks, key=lambda p: -p.amplitude)[:n_peaks], key=lambda p: p.start)
        for k, p in enumerate(best):
            out[c, k] = p.features(fs)
    return out


def peak_counts(X: ArrayLike, fs: float = PAPER_RATE_HZ, method: str = "paper",
                channels: tuple[int, ...] = PAPER_CHANNELS) -> np.ndarray:
    """How many peaks the detector finds in each channel of each trace of X (n, T, C):
    (n, len(channels)) int."""
    return np.array([[len(detect_peaks(x[:, c], fs, method)) for c in channels] for x in X],
                    dtype=int).reshape(len(X), len(channels))


def detector_stats(X: ArrayLike, fs: float = PAPER_RATE_HZ, method: str = "paper",
                   channels: tuple[int, ...] = PAPER_CHANNELS) -> dict[str, float]:
    """How a detector sees a set of traces (n, T, C): mean peaks per channel, the fraction of
    channels with more than two peaks (which the 2-peak vector must drop) and with none."""
    return counts_stats(peak_counts(X, fs, method, channels))


def counts_stats(counts: ArrayLike) -> dict[str, float]:
    """:func:`detector_stats` from the :func:`peak_counts` of a set of traces."""
    counts = np.asarray(counts)
    return {"peaks_per_channel": round(float(counts.mean()), 3),
            "channels_over_2_peaks": round(float((counts > 2).mean()), 4),
            "channels_without_peak": round(float((counts == 0).mean()), 4)}


def feature_names(channels: tuple[int, ...] = PAPER_CHANNELS, n_peaks: int = 2
                  ) -> list[str]:
    """Names of the flattened vector, e.g. ``taxel3_peak1_amplitude`` (taxels 1-based)."""
    return [f"taxel{c + 1}_peak{k + 1}_{f}" for c in channels for k in range(n_peaks)
            for f in FEATURES]


class PeakFeatures(TransformerMixin, BaseEstimator):
    """scikit-learn transformer: X of shape (n_rolls, T, C) (NaN-padded traces) to the flat
    feature matrix (n_rolls, len(channels) * n_peaks * 4).

    ``channels``: which trace columns to use (default the paper's middle ten of twelve).
    Stateless: ``fit`` only checks the input."""

    def __init__(self, fs: float = PAPER_RATE_HZ, n_peaks: int = 2, method: str = "paper",
                 channels: tuple[int, ...] = PAPER_CHANNELS,
                 units: float = THRESHOLD_UNITS, fraction: float = THRESHOLD_FRACTION,
                 merge_gap_s: float = 0.5, min_width_s: float = 0.2) -> None:
        self.fs = fs
        self.n_peaks = n_peaks
        self.method = method
        self.channels = channels
        self.units = units
        self.fraction = fraction
        self.merge_gap_s = merge_gap_s
        self.min_width_s = min_width_s

    def _check(self, X: ArrayLike) -> np.ndarray:  # noqa: N803
        X = np.asarray(X, dtype=float)
        if X.ndim != 3:
            raise ValueError(f"PeakFeatures expects (n_rolls, samples, channels), got {X.shape}")
        if X.shape[1] < X.shape[2]:
            raise ValueError(f"PeakFeatures expects (n_rolls, samples, channels), got {X.shape}:"
                             " fewer samples than channels, so probably transposed")
        check_rate(self.fs)
        if max(self.channels) >= X.shape[2]:
            raise ValueError(f"channel {max(self.channels)} not in traces of {X.shape[2]}")
        if self.method not in METHODS:
            raise ValueError(f"unknown peak method {self.method!r}")
        return X

    def fit(self, X: ArrayLike, y: ArrayLike | None = None) -> PeakFeatures:  # noqa: N803
        X = self._check(X)
        self.n_features_in_ = X.shape[2]
        return self

    def transform(self, X: ArrayLike) -> np.ndarray:  # noqa: N803
        X = self._check(X)
        ch = list(self.channels)
        det = {"units": self.units, "fraction": self.fraction}
        if self.method == "improved":
            det.update(merge_gap_s=self.merge_gap_s, min_width_s=self.min_width_s)
        rows = [peak_features(x[:, ch], self.fs, self.n_peaks, self.method, **det).ravel()
                for x in X]
        return np.asarray(rows)

    def get_feature_names_out(self, input_features: ArrayLike | None = None) -> np.ndarray:
        return np.asarray(feature_names(tuple(self.channels), self.n_peaks), dtype=object)
