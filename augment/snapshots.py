"""Snapshot strips of a dataset's rolls (``etroll augment --snapshots K``, ``etroll dataset
show --strip``): each roll run again with the frame hook through the function that made its
stored row, and checked against it."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from augment.config import AugmentConfig, sample_roll
from augment.dataset import stored_roll
from augment.layout import ROLL_FIELDS, pack
from augment.simulate import STATUS_FAILED, STATUS_OK, STATUS_TRUNCATED, simulate_roll


def snapshot_dir(out: str | os.PathLike[str]) -> Path:
    """Where ``etroll augment --snapshots`` puts a dataset's strips: ``<stem>_snapshots/``
    beside it."""
    out = Path(out)
    return out.with_name(f"{out.stem}_snapshots")


def snapshot_name(index: int) -> str:
    return f"roll_{index:05d}.png"


def snapshot_stored_roll(path: str | os.PathLike[str], index: int,
                         strip: str | os.PathLike[str], renderer: str = "auto",
                         width: int = 480, height: int = 360, force: bool = True) -> dict:
    """Run roll ``index`` of the dataset at ``path`` again, with the frame hook, through
    :func:`simulate_roll` (the function that made its stored row, from the dataset's own
    config), write its snapshot strip to ``strip``, and compare the re-run's arrays with the
    stored ones. Returns ``{"index", "matches_stored", "differs", "renderer", "status"}``
    (``differs``: the fields that are not identical; another etroll version, say)."""
    from twin.snapshots import FrameRecorder
    from twin.strip import write_strip

    stored = stored_roll(path, index)
    cfg = AugmentConfig.from_dict(stored["config"])
    rec = FrameRecorder(width=width, height=height, renderer=renderer)
    with rec:
        row = simulate_roll(cfg, index, stored["samples"], on_tick=rec.on_tick,
                            on_finish=rec.on_finish)
    def as_stored(f, v):  # packed fields compare as the integers the file holds
        return pack(f, v) if f.packed else np.asarray(v)

    differs = [f.name for f in ROLL_FIELDS
               if not np.array_equal(as_stored(f, row[f.name]), as_stored(f, stored[f.name]),
                                     equal_nan=np.asarray(row[f.name]).dtype.kind == "f"
                                     and not f.packed)]
    s = sample_roll(cfg, index)
    c = s.roll_config(cfg)
    status = {STATUS_OK: "ok", STATUS_FAILED: "failed (object lost)",
              STATUS_TRUNCATED: "truncated"}.get(int(row["status"]), "?")
    what = (f"{Path(path).name} roll {index}: {c.object_name}, x0 {c.x0_m * 1e3:+.1f} mm, angle "
            f"{math.degrees(c.angle0_rad):.0f}°, {c.palm} palm, seed {cfg.seed}"
            + ("" if status == "ok" else f", {status}"))
    n = max(int(row["length"]), 1)
    if rec.frames:
        write_strip(rec.frames, np.nan_to_num(stored["calibrated"][:n]), strip, what=what,
                    force=force, metadata={"etroll:dataset": str(path),
                                           "etroll:index": str(index),
                                           "etroll:matches_stored": str(not differs)})
    return {"index": index, "matches_stored": not differs, "differs": differs,
            "renderer": rec.renderer, "status": status, "frames": len(rec.frames)}


def write_snapshots(out: str | os.PathLike[str], count: int, renderer: str = "auto") -> dict:
    """The snapshot strips of the first ``count`` rolls of the dataset at ``out``, in
    :func:`snapshot_dir` (replaced: they follow from the dataset), each roll run again with
    the frame hook through :func:`simulate_roll` and checked against its stored row
    (:func:`snapshot_stored_roll`). The dataset itself is not touched."""
    d = snapshot_dir(out)
    d.mkdir(exist_ok=True)
    results = [snapshot_stored_roll(out, i, d / snapshot_name(i), renderer=renderer)
               for i in range(count)]
    return {"dir": str(d), "files": [str(d / snapshot_name(r["index"])) for r in results],
            "differ": [r["index"] for r in results if not r["matches_stored"]],
            "renderer": results[0]["renderer"] if results else None}
