"""The animation of a roll: every frame of a :class:`twin.snapshots.FrameRecorder`'s animation
track, the annotated hand (:func:`twin.snapshots.annotate`) on the left and the taxel heatmap
(time x taxel, calibrated) growing beside it up to the frame's sample, written as a GIF (Pillow)
or MP4 (imageio-ffmpeg, optional) by :func:`write_animation` (``etroll snapshot --gif``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from twin.procedure import TABLE_I
from twin.render import font
from twin.snapshots import Frame, annotate, band_height, colour_index, colour_lut, colour_scale_n
from urdf.spec import DEFAULT_GRIPPER

#: The largest animation frame rate: the roll's own sample rate (45 Hz); past it frames repeat.
MAX_FPS = DEFAULT_GRIPPER.taxels.sample_rate_hz


@dataclass(frozen=True)
class AnimationLayout:
    """Where the parts of an animation frame go (pixels)."""

    width: int
    height: int
    hand_width: int  # the rendered hand (left)
    render_height: int  # its picture; the text band under it
    font_px: int

    @classmethod
    def of(cls, width: int, height: int) -> AnimationLayout:
        fp = int(max(9, min(14, height // 24)))
        render_h = height - band_height(fp)
        if render_h < 60 or width < 200:
            raise ValueError(f"animation size {width}x{height} is too small; at least 200 x "
                             f"{band_height(fp) + 60} pixels")
        hand_w = int(min(width - 140, round(render_h * 4 / 3)))
        if hand_w < 60:
            raise ValueError(f"animation size {width}x{height} is too small for the hand and "
                             "the heatmap side by side; make it wider")
        return cls(width, height, hand_w, render_h, fp)


@dataclass
class _Heatmap:
    """The time x taxel heatmap panel, drawn once; each frame reveals it up to its sample."""

    panel: np.ndarray  # (H, Wp, 3) the full panel (every sample)
    blank: np.ndarray  # the same without data
    x_of_sample: np.ndarray  # (T,) the plot column of each sample
    plot: tuple[int, int, int, int]  # x0, y0, x1, y1 of the plot area


def _heatmap(calibrated_n: np.ndarray, t_s: np.ndarray, phase: np.ndarray,
             names: Sequence[str], width: int, height: int, fp: int, vmax: float,
             lut: np.ndarray) -> _Heatmap:
    from PIL import Image, ImageDraw

    cal = np.asarray(calibrated_n, float)
    T, n = cal.shape
    f, small = font(fp), font(max(8, fp - 2))
    img = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    left = int(draw.textlength("12", font=small)) + 10
    right = 44
    top = fp + 10
    bottom = 2 * fp + 12
    x0, y0, x1, y1 = left, top, width - right, height - bottom
    pw, ph = x1 - x0, y1 - y0
    draw.text((x0, 3), "taxels, calibrated (N)", fill=(0, 0, 0), font=f)
    # data: column c shows sample floor(c T / pw); row r shows taxel n-1-floor(r n / ph)
    cols = np.minimum((np.arange(pw) * T) // max(pw, 1), T - 1)
    rows = n - 1 - np.minimum((np.arange(ph) * n) // max(ph, 1), n - 1)
    data = lut[colour_index(cal[cols][:, rows].T, vmax)]
    blank = np.asarray(img, dtype=np.uint8).copy()
    full = blank.copy()
    full[y0:y1, x0:x1] = data
    blank[y0:y1, x0:x1] = 245
    x_of_sample = x0 + np.minimum((np.arange(T) * pw) // max(T, 1), pw - 1)
    for base in (blank, full):
        im = Image.fromarray(base)
        d = ImageDraw.Draw(im)
        d.rectangle((x0 - 1, y0 - 1, x1, y1), outline=(0, 0, 0))
        # taxel ticks: every taxel where rows are tall enough, else 1, 6, 12
        every = [*range(n)] if ph / n >= fp else [0, n // 2 - 1, n - 1]
        for i in every:
            yc = y0 + (n - 1 - i + 0.5) * ph / n
            lab = str(i + 1)
            d.text((x0 - 4 - d.textlength(lab, font=small), yc - fp / 2 + 1), lab,
                   fill=(0, 0, 0), font=small)
        # time ticks
        dur = float(t_s[-1] - t_s[0]) if T > 1 else 1.0
        step = next(s for s in (1, 2, 5, 10, 20, 50, 100, 200, 500) if dur / s <= 8)
        for tt in np.arange(0.0, dur + 1e-9, step):
            xx = x0 + tt / max(dur, 1e-9) * (pw - 1)
            d.line([(xx, y1), (xx, y1 + 3)], fill=(0, 0, 0))
            lab = f"{tt:g}"
            d.text((xx - d.textlength(lab, font=small) / 2, y1 + 4), lab, fill=(0, 0, 0),
                   font=small)
        lab = "time (s); taxel 1 at the finger base"
        d.text((x0 + (pw - d.textlength(lab, font=small)) / 2, y1 + fp + 6), lab,
               fill=(0, 0, 0), font=small)
        # phase boundaries, with their Table I step numbers
        starts = np.flatnonzero(np.diff(np.asarray(phase, int)) != 0) + 1
        edges = [0, *starts.tolist(), T]
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            if a > 0:
                xa = int(x_of_sample[a])
                for yy in range(y0, y1, 4):
                    d.point((xa, yy), fill=(150, 150, 150))
            ph_i = int(phase[a])
            lab = str(ph_i + 1)
            xm = (x_of_sample[a] + x_of_sample[b - 1]) / 2
            d.text((xm - d.textlength(lab, font=small) / 2, y0 + 1), lab,
                   fill=(170, 170, 170), font=small)
        # colour bar
        cx0, cx1 = x1 + 8, x1 + 18
        ramp = lut[np.linspace(255, 0, ph).round().astype(int)]
        im.paste(Image.fromarray(np.repeat(ramp[:, None], cx1 - cx0, axis=1)), (cx0, y0))
        d.rectangle((cx0 - 1, y0 - 1, cx1, y1), outline=(0, 0, 0))
        d.text((cx1 + 3, y0 - 2), f"{vmax:.2g}", fill=(0, 0, 0), font=small)
        d.text((cx1 + 3, y1 - fp + 2), "0", fill=(0, 0, 0), font=small)
        base[...] = np.asarray(im, dtype=np.uint8)
    return _Heatmap(full, blank, x_of_sample, (x0, y0, x1, y1))


def animation_images(frames: Sequence[Frame], calibrated_n: np.ndarray, t_s: np.ndarray,
                     phase: np.ndarray, layout: AnimationLayout,
                     phase_names: Sequence[str] = tuple(p.name for p in TABLE_I.phases)
                     ) -> Iterator[np.ndarray]:
    """Each animation frame (H, W, 3) uint8: the annotated hand on the left, the heatmap of
    every taxel's calibrated reading up to the frame's sample on the right (a cursor at it)."""
    cal = np.asarray(calibrated_n, float)
    vmax = colour_scale_n(cal)
    lut = colour_lut()
    hw = layout.hand_width
    heat = _heatmap(cal, np.asarray(t_s, float), phase, phase_names, layout.width - hw,
                    layout.height, layout.font_px, vmax, lut)
    x0, y0, x1, y1 = heat.plot
    for f in frames:
        if f.image.shape[:2] != (layout.render_height, hw):
            raise ValueError(f"frame of {f.image.shape[1]}x{f.image.shape[0]} pixels; this "
                             f"layout renders the hand at {hw}x{layout.render_height}")
        k = min(f.k, cal.shape[0] - 1)
        out = np.full((layout.height, layout.width, 3), 255, np.uint8)
        hand = annotate(f, cal[k], vmax, size_px=layout.font_px, lut=lut)
        out[:hand.shape[0], :hw] = hand[:layout.height, :hw]
        panel = heat.blank.copy()
        xk = int(heat.x_of_sample[k])
        panel[y0:y1, x0:xk + 1] = heat.panel[y0:y1, x0:xk + 1]
        panel[y0:y1, min(xk + 1, x1 - 1)] = (40, 120, 255)  # the cursor
        out[:, hw:] = panel
        yield out


def gif_delay_cs(fps: float) -> int:
    """A GIF frame's delay in hundredths of a second (the format's unit), at least 2 (browsers
    slow shorter delays to 0.1 s)."""
    return int(max(2, round(100.0 / fps)))


def playback(fps: float, speed: float, fmt: str) -> dict:
    """How an animation plays: frames every ``speed / fps`` s of roll time, shown for
    ``1 / fps`` s (a GIF: rounded to its 0.01 s unit), so roll time runs ``speed_up`` times
    faster than real time."""
    shown = gif_delay_cs(fps) / 100.0 if fmt == "gif" else 1.0 / fps
    return {"fps": fps, "roll_s_per_frame": speed / fps, "shown_s_per_frame": shown,
            "speed_up": round(speed / fps / shown, 4)}


def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


MP4_MISSING = ("writing MP4 needs imageio-ffmpeg: pip install 'etroll-twin[anim]' "
               "(or write a .gif)")


def write_animation(images: Callable[[], Iterator[np.ndarray]] | Sequence[np.ndarray],
                    path: str | os.PathLike[str], fps: float, force: bool = True,
                    comment: str = "", count: int | None = None) -> int:
    """Write animation frames (H, W, 3) uint8 to ``path``: GIF through Pillow (one palette for
    the whole animation, from a spread of frames; no dithering: identical input, identical
    bytes) or MP4 (H.264, through imageio-ffmpeg). Atomic; returns the frame count.

    ``images``: the frames, or a function that makes them afresh (an iterator each call) with
    their ``count``: then no frame is kept as RGB (a GIF: a first pass for the palette's
    frames, a second that quantises each frame as it is made; an MP4: one pass), so memory
    holds one RGB frame, not the whole animation's."""
    from pathlib import Path

    from common.files import write_atomically

    fmt = Path(path).suffix.lower().lstrip(".")
    if callable(images):
        make, n = images, count
        if n is None:
            raise ValueError("a frame factory needs the frame count")
    else:
        kept = list(images)
        make, n = (lambda: iter(kept)), len(kept)
    if not n:
        raise ValueError("no animation frames")
    if fmt == "gif":
        from PIL import Image

        step = max(1, n // 6)  # the palette from a spread of frames, side by side
        sample = [Image.fromarray(f) for i, f in enumerate(make()) if i % step == 0]
        mosaic = Image.new("RGB", (sample[0].width * len(sample), sample[0].height))
        for i, im in enumerate(sample):
            mosaic.paste(im, (i * im.width, 0))
        palette = mosaic.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
        del sample, mosaic

        def fill(tmp: str) -> None:
            quant = (Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE)
                     for f in make())
            next(quant).save(tmp, format="GIF", save_all=True, append_images=quant,
                             duration=gif_delay_cs(fps) * 10, loop=0, optimize=False,
                             comment=comment.encode()[:255] if comment else b"")
    elif fmt == "mp4":
        try:
            import imageio_ffmpeg
        except ImportError:
            raise RuntimeError(MP4_MISSING) from None

        def fill(tmp: str) -> None:
            frames = make()
            first = next(frames)
            h, w = first.shape[:2]
            params = ["-f", "mp4"] + (["-metadata", f"comment={comment}"] if comment else [])
            writer = imageio_ffmpeg.write_frames(tmp, (w, h), fps=fps, codec="libx264",
                                                 pix_fmt_out="yuv420p", macro_block_size=1,
                                                 quality=7, output_params=params,
                                                 ffmpeg_log_level="error")
            writer.send(None)
            writer.send(np.ascontiguousarray(first))
            for f in frames:
                writer.send(np.ascontiguousarray(f))
            writer.close()
    else:
        raise ValueError(f"{path}: unsupported animation format; use .gif or .mp4")
    write_atomically(path, fill, force=force)
    return n
