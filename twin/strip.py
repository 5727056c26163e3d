"""The strip of a roll's frames, like the paper's Fig. 5: each :class:`twin.snapshots.Frame`
annotated (:func:`twin.snapshots.annotate`) with the roll's sensed traces at its own sample and
laid out in one row with captions (a), (b), ...; the renderer is named in the caption and, with
every frame's text as data, in the PNG's metadata (``etroll snapshot --out``, the dataset's
strips).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence

import numpy as np

from twin.render import TINY
from twin.snapshots import COLORMAP, Frame, annotate, colour_lut, colour_scale_n


def _letters() -> Iterator[str]:
    i = 0
    while True:
        yield "".join(chr(97 + d) for d in _digits(i))
        i += 1


def _digits(i: int) -> list[int]:
    out = []
    while True:
        out.insert(0, i % 26)
        i = i // 26 - 1
        if i < 0:
            return out


def strip_caption(frames: Sequence[Frame], vmax_n: float, what: str = "") -> str:
    renderer = frames[0].renderer if frames else TINY
    w, h = (frames[0].camera.width, frames[0].camera.height) if frames else (0, 0)
    return (f"{what + '. ' if what else ''}Seen from -y, the rolling plane; rendered in "
            f"PyBullet's DIRECT mode by {renderer}, {w} x {h} per frame. Bar along the sensing "
            f"finger (left): each taxel's calibrated reading at that instant, 0-{vmax_n:.2f} N "
            f"({COLORMAP}), taxel 1 at the finger base; dots: contact points on the taxel strip "
            "(light blue) and on the rubber pad (green).")


def write_strip(frames: Sequence[Frame], calibrated_n: np.ndarray, path: str | os.PathLike[str],
                what: str = "", force: bool = True, metadata: dict | None = None) -> None:
    """The frames annotated with ``calibrated_n`` (T, n) N (the roll's sensed traces) and laid
    out in one row with captions (a), (b), ... like the paper's Fig. 5; the renderer is named
    in the caption and, with every frame's text as data, in the PNG's metadata."""
    from twin.plots import frames_figure

    if not frames:
        raise ValueError("no frames to lay out")
    cal = np.asarray(calibrated_n, float)
    vmax = colour_scale_n(cal)
    lut = colour_lut()
    images = []
    for letter, f in zip(_letters(), frames, strict=False):
        k = min(f.k, cal.shape[0] - 1)
        images.append((f"({letter}) {f.event}", annotate(f, cal[k], vmax, lut=lut)))
    meta = {"Renderer": frames[0].renderer,
            "etroll:frames": json.dumps([f.fields() for f in frames]),
            "etroll:colour_scale_n": f"{vmax:.6g}", **(metadata or {})}
    frames_figure(images, path, columns=len(images), force=force,
                  caption=strip_caption(frames, vmax, what), metadata=meta)
