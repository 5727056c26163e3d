"""Figures of the classification: the confusion matrix (paper Fig. 13) and the detected peak
features on a few channels (paper Fig. 12)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from sklearn.metrics import ConfusionMatrixDisplay  # noqa: E402

from learn.features import PAPER_CHANNELS, PAPER_RATE_HZ, check_rate, detect_peaks, threshold  # noqa: E402


def _save(fig: plt.Figure, path: str | os.PathLike[str], dpi: int, force: bool) -> None:
    """Save atomically as PNG, a regular file only (common.files), and close the figure."""
    from common.files import write_atomically

    try:
        write_atomically(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"), force=force)
    finally:
        plt.close(fig)


def confusion_figure(cm: np.ndarray, names: list[str], title: str,
                     path: str | os.PathLike[str], force: bool = True) -> None:
    """The confusion matrix (paper Fig. 13): rows the true class, columns the predicted one,
    cells counts of rolls. Class labels are rotated and sized so that five or more fit."""
    cm = np.asarray(cm)
    if cm.shape != (len(names), len(names)):
        raise ValueError(f"confusion matrix {cm.shape} does not match {len(names)} classes")
    n = len(names)
    side = max(4.2, 1.0 + 0.75 * n)
    fig, ax = plt.subplots(figsize=(side + 0.4, side))
    ConfusionMatrixDisplay(cm, display_labels=names).plot(ax=ax, cmap="Blues", colorbar=False)
    small = 9 if n <= 4 else 8
    ax.set_xticks(range(n), names, rotation=35, ha="right", rotation_mode="anchor",
                  fontsize=small)
    ax.set_yticks(range(n), names, fontsize=small)
    ax.set_xlabel("predicted class", fontsize=9)
    ax.set_ylabel("true class", fontsize=9)
    ax.set_title(f"{title}\n(counts of rolls)", fontsize=10)
    fig.tight_layout()
    _save(fig, path, dpi=110, force=force)


def peaks_figure(traces: list[np.ndarray], titles: list[str], path: str | os.PathLike[str],
                 fs: float = PAPER_RATE_HZ, rows: int = 3, used: tuple[int, ...] = PAPER_CHANNELS,
                 method: str = "paper", force: bool = True) -> None:
    """One column per sample, one row per channel (the sample's ``rows`` strongest used
    channels): the calibrated, filtered trace (N) against time (s) with the Table II markers,
    start (green right triangle), end (red left triangle), peak (purple down triangle),
    temporal mid-point (black diamond), as Fig. 12, and the detection threshold (dashed)."""
    fs = check_rate(fs)
    if len(traces) != len(titles) or not traces:
        raise ValueError("peaks_figure needs one title per trace, and at least one trace")
    fig, axes = plt.subplots(rows, len(traces), figsize=(4.2 * len(traces), 1.8 * rows + 0.7),
                             sharex=True, squeeze=False)
    for j, (x, title) in enumerate(zip(traces, titles, strict=True)):
        t = np.arange(x.shape[0]) / fs
        strength = np.nanmax(x[:, list(used)], axis=0)
        channels = sorted(np.asarray(used)[np.argsort(strength)[::-1][:rows]].tolist())
        for i, c in enumerate(channels):
            ax = axes[i, j]
            y = x[:, c]
            ax.plot(t, y, color="0.3", lw=1, label="calibrated, filtered reading")
            ax.axhline(threshold(y), color="0.5", lw=0.8, ls="--", label="threshold (Table II)")
            for p in detect_peaks(y, fs, method):
                end = min(p.end, len(y) - 1)
                ax.plot(t[p.start], y[p.start], ">", color="green", ms=6, label="peak start")
                ax.plot(t[end], y[end], "<", color="red", ms=6, label="peak end")
                ax.plot(t[p.top], p.amplitude, "v", color="purple", ms=7, label="peak (amplitude)")
                mid = 0.5 * (p.start + p.end) / fs
                ax.plot(mid, np.interp(mid, t, np.nan_to_num(y)), "D", color="black", ms=4,
                        label="temporal mid-point")
            ax.set_ylabel(f"taxel {c + 1} (N)", fontsize=8)
            ax.tick_params(labelsize=8)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(title, fontsize=10)
        axes[-1, j].set_xlabel("time from the start of the procedure (s)", fontsize=8)
    handles: dict[str, object] = {}
    for ax in axes.ravel():
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(6, len(handles)),
               fontsize=8, frameon=False)
    fig.suptitle(f"Table II peaks ({method} detector), the {rows} strongest taxels of each roll",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    _save(fig, path, dpi=100, force=force)
