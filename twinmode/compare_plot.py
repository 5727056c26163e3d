"""The figure of ``etroll compare --plot``: a session's real and predicted traces on the
compared channels, shifted by the offset :func:`twinmode.compare.compare_traces` found, as small
multiples above the two heatmaps (channels x time) on one colour scale.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any

from twinmode.compare import aligned
from twinmode.compare_io import FILTER_WINDOW, Session
from twinmode.trace_metrics import taxel_name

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
    rs, ps = aligned(session.t.size, lag)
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
