"""Figures (matplotlib, headless): the paper's Fig. 10 for one roll, and frames of a roll."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save_figure(fig, path: str | os.PathLike[str], dpi: int = 110, force: bool = True) -> None:
    """Save a matplotlib figure atomically as PNG (a regular file only; see common.files) and
    close it."""
    from common.files import write_atomically

    try:
        write_atomically(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"), force=force)
    finally:
        plt.close(fig)


#: Paper Fig. 10: line plots "between 18 and 32 seconds".
FIG10_WINDOW_S = (18.0, 32.0)


def pick_channels(traces, window: slice, count: int = 2) -> list[int]:
    """The ``count`` used channels with the highest filtered peak in the window."""
    used = np.asarray(traces.used_channels)
    peaks = traces.filtered_n[window][:, used].max(axis=0)
    return sorted(int(c) for c in used[np.argsort(peaks)[::-1][:count]])


def fig10(roll, traces, path: str | os.PathLike[str], window_s: tuple[float, float] | None = None,
          channels: list[int] | None = None, force: bool = True) -> list[int]:
    """Temporal heatmap of the ten used channels and line plots of two of them, over the same
    time window (default 18-32 s, as the paper's Fig. 10). Returns the plotted channels
    (0-based)."""
    lo, hi = window_s or FIG10_WINDOW_S
    t = roll.t_s
    sel = slice(int(np.searchsorted(t, lo)), int(np.searchsorted(t, hi)))
    used = list(traces.used_channels)
    data = traces.filtered_n[sel][:, used]
    channels = channels or pick_channels(traces, sel)
    fig, axes = plt.subplots(2, 2, figsize=(7.5, 5.6), sharex="col",
                             gridspec_kw={"height_ratios": [1.1, 1], "width_ratios": [40, 1]})
    (ax_h, ax_cb), (ax_l, ax_off) = axes
    ax_off.axis("off")
    im = ax_h.imshow(data.T, aspect="auto", origin="lower", cmap="inferno",
                     extent=(t[sel][0], t[sel][-1], used[0] + 0.5, used[-1] + 1.5),
                     vmin=0.0, vmax=max(float(data.max()), 1e-6), interpolation="nearest")
    ax_h.set_ylabel("taxel (1 = finger base)")
    ax_h.set_yticks([c + 1 for c in used])
    fig.colorbar(im, cax=ax_cb, label="calibrated (N)")
    for c in channels:
        ax_l.plot(t[sel], traces.filtered_n[sel, c], label=f"taxel {c + 1}")
    ax_l.set_xlabel("time from the start of the procedure (s)")
    ax_l.set_ylabel("calibrated reading (N)")
    ax_l.legend(loc="upper right")
    ax_l.grid(alpha=0.3)
    s = roll.config
    fig.suptitle(f"{s.object_name}, {lo:g}-{hi:g} s: seed {s.seed}, x0 {s.x0_m * 1e3:+.1f} mm, "
                 f"angle {np.degrees(s.angle0_rad):.0f} deg, {s.palm} palm (moving average 20)",
                 fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110, force=force)
    return channels


def frames_figure(images: list[tuple[str, np.ndarray]], path: str | os.PathLike[str],
                  columns: int = 5, force: bool = True, dpi: int = 100,
                  caption: str | None = None) -> None:
    """Lay out rendered frames (title, RGB image) in a grid at their own resolution (one image
    pixel per figure pixel at ``dpi``) and save it; ``caption`` goes under the grid."""
    if not images:
        raise ValueError("no frames to lay out")
    columns = max(1, min(columns, len(images)))
    rows = (len(images) + columns - 1) // columns
    h, w = images[0][1].shape[:2]
    if caption:  # wrapped to the grid's width (about 6 px a character at 9 pt and 100 dpi)
        import textwrap

        caption = textwrap.fill(caption, width=max(20, int(columns * w / dpi * 100 / 6)))
    title_in = 0.3
    caption_in = 0.15 + 0.17 * (caption.count("\n") + 1) if caption else 0.0
    fig, axes = plt.subplots(rows, columns, squeeze=False,
                             figsize=(columns * w / dpi, rows * (h / dpi + title_in) + caption_in))
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (title, img) in zip(axes.ravel(), images, strict=False):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(title, fontsize=10)
    if caption:
        fig.text(0.5, 0.01, caption, ha="center", va="bottom", fontsize=9)
    height_in = fig.get_figheight()
    fig.subplots_adjust(left=0, right=1, bottom=caption_in / height_in,
                        top=1 - title_in / height_in, wspace=0.02, hspace=title_in / (h / dpi))
    save_figure(fig, path, dpi=dpi, force=force)
