"""Figures (matplotlib, headless): the paper's Fig. 10 for one roll, a stored roll's traces, and
frames of a roll."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save_figure(fig, path: str | os.PathLike[str], dpi: int = 110, force: bool = True,
                metadata: dict[str, str] | None = None) -> None:
    """Save a matplotlib figure atomically as PNG (a regular file only; see common.files) and
    close it; ``metadata`` become the PNG's text chunks."""
    from common.files import write_atomically

    try:
        write_atomically(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png",
                                                       metadata=metadata), force=force)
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
                  caption: str | None = None, metadata: dict[str, str] | None = None) -> None:
    """Lay out rendered frames (title, RGB image) in a grid at their own resolution (one image
    pixel per figure pixel at ``dpi``) and save it; ``caption`` goes under the grid,
    ``metadata`` into the PNG's text chunks."""
    if not images:
        raise ValueError("no frames to lay out")
    columns = max(1, min(columns, len(images)))
    rows = (len(images) + columns - 1) // columns
    h, w = images[0][1].shape[:2]
    if caption:  # wrapped to the grid's width (about 7 px a character at 9 pt and 100 dpi)
        import textwrap

        caption = textwrap.fill(caption, width=max(20, int(columns * w / dpi * 100 / 7)))
    title_px = 30
    caption_px = (15 + 17 * (caption.count("\n") + 1)) if caption else 0
    width_px, height_px = columns * w, rows * (h + title_px) + caption_px
    fig = plt.figure(figsize=(width_px / dpi, height_px / dpi))
    for i, (title, img) in enumerate(images):  # each frame on exactly its own pixels
        row, col = divmod(i, columns)
        top = height_px - row * (h + title_px) - title_px
        ax = fig.add_axes((col * w / width_px, (top - h) / height_px, w / width_px,
                           h / height_px))
        ax.axis("off")
        ax.imshow(img, interpolation="nearest", extent=(0, w, h, 0))
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(title, fontsize=10)
    if caption:
        fig.text(0.5, 5 / height_px, caption, ha="center", va="bottom", fontsize=9)
    save_figure(fig, path, dpi=dpi, force=force, metadata=metadata)


def stored_roll_figure(t_s: np.ndarray, calibrated_n: np.ndarray, used_channels, phase,
                       phase_names, theta_rad: np.ndarray, palm_width_m: np.ndarray,
                       title: str, path: str | os.PathLike[str], filter_window: int = 20,
                       force: bool = True) -> list[int]:
    """A stored roll over its whole duration, from its arrays alone (``etroll dataset show``):
    the temporal heatmap of the used channels' calibrated readings (moving average of
    ``filter_window``, as the paper's Fig. 10) with the Table I steps marked, the two channels
    with the highest peaks, and the finger angles with the palm width. Returns the plotted
    channels (0-based)."""
    from twin.sensor import moving_average

    t = np.asarray(t_s, float)
    filtered = moving_average(np.asarray(calibrated_n, float), filter_window)
    used = [int(c) for c in used_channels]
    data = filtered[:, used]
    peaks = data.max(axis=0)
    channels = sorted(used[i] for i in np.argsort(peaks)[::-1][:2])
    fig, axes = plt.subplots(3, 2, figsize=(8.0, 7.2), sharex="col",
                             gridspec_kw={"height_ratios": [1.2, 1, 0.9], "width_ratios": [40, 1]})
    (ax_h, ax_cb), (ax_l, off1), (ax_j, off2) = axes
    off1.axis("off")
    off2.axis("off")
    end = t[-1] + (t[1] - t[0] if len(t) > 1 else 1.0)
    im = ax_h.imshow(data.T, aspect="auto", origin="lower", cmap="inferno",
                     extent=(t[0], end, used[0] + 0.5, used[-1] + 1.5),
                     vmin=0.0, vmax=max(float(np.nanmax(data)), 1e-6), interpolation="nearest")
    ax_h.set_ylabel("taxel (1 = finger base)")
    ax_h.set_yticks([c + 1 for c in used])
    fig.colorbar(im, cax=ax_cb, label="calibrated (N)")
    phase = np.asarray(phase, int)
    starts = [0, *(np.flatnonzero(np.diff(phase) != 0) + 1).tolist()]
    for ax in (ax_h, ax_l, ax_j):
        for s in starts[1:]:
            ax.axvline(t[s], color="0.6" if ax is not ax_h else "w", lw=0.8, ls="--")
    for a, b in zip(starts, [*starts[1:], len(t)], strict=True):  # Table I steps, named
        p = int(phase[a])
        name = phase_names[p] if 0 <= p < len(phase_names) else "?"
        wide = (t[b - 1] - t[a]) > 0.15 * (end - t[0])
        ax_h.text((t[a] + t[b - 1]) / 2, used[-1] + 1.55, f"{p + 1}: {name}" if wide else
                  f"{p + 1}", ha="center", va="bottom", fontsize=8)
    for c in channels:
        ax_l.plot(t, filtered[:, c], label=f"taxel {c + 1}")
    ax_l.set_ylabel("calibrated (N)")
    ax_l.legend(loc="upper right", fontsize=8)
    ax_l.grid(alpha=0.3)
    theta = np.degrees(np.asarray(theta_rad, float))
    lines = ax_j.plot(t, theta[:, 0], label="sensing finger", color="tab:blue")
    lines += ax_j.plot(t, theta[:, 1], label="rubber finger", color="tab:red", ls="--")
    ax_j.set_ylabel("finger angle (deg)")
    ax_j.set_xlabel("time from the start of the procedure (s)")
    ax_w = ax_j.twinx()
    lines += ax_w.plot(t, np.asarray(palm_width_m, float) * 1e3, color="0.3", ls=":",
                       label="palm width")
    ax_w.set_ylabel("palm width (mm)")
    ax_j.legend(lines, [ln.get_label() for ln in lines], loc="lower left", fontsize=8)
    ax_j.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110, force=force)
    return channels
