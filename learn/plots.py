"""Figures of the classification: the confusion matrix (paper Fig. 13) and the detected peak
features on a few channels (paper Fig. 12)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from sklearn.metrics import ConfusionMatrixDisplay  # noqa: E402

from learn.features import detect_peaks  # noqa: E402


def confusion_figure(cm: np.ndarray, names: list[str], title: str,
                     path: str | os.PathLike[str]) -> None:
    fig, ax = plt.subplots(figsize=(4.6, 4.0))
    ConfusionMatrixDisplay(cm, display_labels=names).plot(ax=ax, cmap="Blues", colorbar=False)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def peaks_figure(traces: list[np.ndarray], titles: list[str], path: str | os.PathLike[str],
                 fs: float = 45.0, rows: int = 3, used: tuple[int, ...] = tuple(range(1, 11)),
                 method: str = "paper") -> None:
    """One column per sample, one row per channel (the sample's ``rows`` strongest used
    channels): the trace with the Table II markers, start (green right triangle), end (red left
    triangle), peak (purple down triangle), temporal mid-point (black diamond), as Fig. 12."""
    fig, axes = plt.subplots(rows, len(traces), figsize=(4.2 * len(traces), 1.8 * rows),
                             sharex=True, squeeze=False)
    for j, (x, title) in enumerate(zip(traces, titles, strict=True)):
        t = np.arange(x.shape[0]) / fs
        strength = np.nanmax(x[:, list(used)], axis=0)
        channels = sorted(np.asarray(used)[np.argsort(strength)[::-1][:rows]].tolist())
        for i, c in enumerate(channels):
            ax = axes[i, j]
            y = x[:, c]
            ax.plot(t, y, color="0.3", lw=1)
            for p in detect_peaks(y, fs, method):
                end = min(p.end, len(y) - 1)
                ax.plot(t[p.start], y[p.start], ">", color="green", ms=6)
                ax.plot(t[end], y[end], "<", color="red", ms=6)
                ax.plot(t[p.top], p.amplitude, "v", color="purple", ms=7)
                mid = 0.5 * (p.start + p.end) / fs
                ax.plot(mid, np.interp(mid, t, np.nan_to_num(y)), "D", color="black", ms=4)
            ax.set_ylabel(f"taxel {c + 1}", fontsize=8)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(title, fontsize=10)
        axes[-1, j].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
